//! The SLAM system: stereo tracking and (inline) local mapping, after ORB-SLAM2's `Tracking`
//! and `LocalMapping`.
//!
//! Per frame: extract features in both images, match them along the rows ([`crate::frame`]),
//! then
//! 1. **initialise** from the first frame with at least `min_init_points` stereo keypoints: it
//!    becomes keyframe 0 at the world origin and each stereo keypoint a map point;
//! 2. **track** with the constant-velocity model `T_c_w ≈ V · T_c_w,last`,
//!    `V = T_c_w,last · T_w_c,last−1`, by projection-guided matching (window 7 px, doubled when
//!    fewer than 20 matches) and pose-only optimisation; if that fails (or without a velocity),
//!    fall back on the **reference keyframe** (descriptor matching, pose of the last frame as
//!    the initial guess);
//! 3. **track the local map**: local keyframes = the keyframes observing the frame's points
//!    plus their 10 best covisibles (at most 80), local points = their map points; project,
//!    match, optimise again; tracking succeeds with ≥ 30 inliers (ORB-SLAM2);
//! 4. **keyframe decision** (ORB-SLAM2 stereo): with `n_ref` = points of the reference keyframe
//!    with ≥ 3 observations (2 while the map has ≤ 2 keyframes; a stereo observation counts 2), "need close" = tracked close points < 100
//!    and untracked close points > 70; insert when
//!    `(frames since last KF ≥ max_frames ∨ frames since last KF ≥ min_frames ∨ inliers <
//!    0.25 n_ref ∨ need close) ∧ (inliers < 0.75 n_ref ∨ need close) ∧ inliers > 15`
//!    (local mapping is always idle in the inline mode, so the second clause of c1 holds);
//! 5. **new keyframe**: its matched points gain an observation; its close stereo keypoints
//!    (depth < 35 b) without a point become new map points, sorted by depth, at least 100;
//! 6. **local mapping** (inline, deterministic order): covisibility update, culling of recent
//!    map points (found/visible < 0.25, or fewer than 2 observing keyframes two keyframes after
//!    creation), new points between the keyframe and its 10 best covisibles
//!    ([`crate::triangulation`]), local bundle adjustment over the keyframe and its covisibles with the other
//!    observers fixed (5 robust iterations, outliers removed, 10 more without the kernel, as
//!    ORB-SLAM2), then removal of the observations that are still outliers, and keyframe culling
//!    (90 % of the close points seen by ≥ 3 other keyframes at the same or a finer octave); the
//!    pose of a culled keyframe is kept relative to its parent so the trajectory stays complete.
//!
//! **Partial (not yet implemented)**: triangulation of keypoints *without* a stereo match
//! (epipolar search), fusion of duplicate points, relocalisation (a lost frame is retried against
//! the reference keyframe), and the threaded local-mapping mode: local mapping always runs
//! inline after the keyframe is created, which is ORB-SLAM2's `--deterministic` order.
//! All containers iterate in id order and the optimisers reduce in a fixed order, so a run is
//! bitwise reproducible.

use crate::descriptor::DescriptorKind;
use crate::frame::{stereo_match, Frame, StereoOptions};
use crate::map::{FrameFeatures, KeyFrameId, Map, MapPointId, ScalePyramid};
use crate::matcher::{
    project_in_frustum, search_by_descriptor, search_by_projection_last, search_local_points,
    MatchThresholds, Projection,
};
use crate::optim::{
    bundle_adjust, optimize_pose, BaObservation, BaOptions, BaProblem, Measurement,
    PoseObservation, PoseOptOptions,
};
use crate::{Result, SlamError};
use ssp_features::{Extractor, Features, GrayImage};
use ssp_geometry::{Se3, StereoRig, Vec2, Vec3};
use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

/// Minimum matches of the motion-model search before optimising (ORB-SLAM2: 20).
const MIN_MOTION_MATCHES: usize = 20;
/// Minimum inliers after a pose optimisation of steps 2 (ORB-SLAM2: 10).
const MIN_POSE_INLIERS: usize = 10;
/// Minimum matches of the reference-keyframe search (ORB-SLAM2: 15).
const MIN_REFERENCE_MATCHES: usize = 15;
/// Minimum inliers after tracking the local map (ORB-SLAM2: 30).
const MIN_LOCAL_MAP_INLIERS: usize = 30;
/// Projection window of the motion-model search for stereo (ORB-SLAM2: th = 7).
const MOTION_WINDOW: f64 = 7.0;
/// Window factor of the local-map search (ORB-SLAM2: th = 1 for stereo).
const LOCAL_MAP_WINDOW: f64 = 1.0;
/// Best covisibles added per local keyframe (ORB-SLAM2: 10).
const LOCAL_COVISIBLES: usize = 10;
/// Maximum local keyframes (ORB-SLAM2: 80).
const MAX_LOCAL_KEYFRAMES: usize = 80;
/// Keyframe decision constants (ORB-SLAM2 `NeedNewKeyFrame`, stereo).
const CLOSE_TRACKED_MAX: usize = 100;
/// See [`CLOSE_TRACKED_MAX`].
const CLOSE_UNTRACKED_MIN: usize = 70;
/// See [`CLOSE_TRACKED_MAX`].
const REF_RATIO: f64 = 0.75;
/// See [`CLOSE_TRACKED_MAX`].
const WEAK_RATIO: f64 = 0.25;
/// See [`CLOSE_TRACKED_MAX`].
const MIN_KF_INLIERS: usize = 15;
/// Minimum new close points per keyframe (ORB-SLAM2 `CreateNewKeyFrame`: 100).
const MIN_NEW_CLOSE_POINTS: usize = 100;
/// Recent map point culling (ORB-SLAM2 `MapPointCulling`): minimum found ratio.
const MIN_FOUND_RATIO: f64 = 0.25;
/// Keyframes after creation when a point must be seen by at least 2 keyframes.
const CULL_AFTER_KFS: u32 = 2;
/// Keyframes after creation when a point leaves the recent list.
const RECENT_KFS: u32 = 3;
/// Keyframe culling (ORB-SLAM2): other observers needed for a point to be redundant.
const REDUNDANT_OBSERVERS: usize = 3;
/// Keyframe culling: fraction of redundant close points that makes a keyframe redundant.
const REDUNDANT_RATIO: f64 = 0.9;
/// Local BA: robust iterations, then iterations without outliers (ORB-SLAM2: 5 + 10).
const LBA_ROBUST_ITERATIONS: usize = 5;
/// See [`LBA_ROBUST_ITERATIONS`].
const LBA_REFINE_ITERATIONS: usize = 10;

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
}

impl SlamConfig {
    /// Defaults for a rig and pyramid (KITTI: 10 fps, ThDepth 35, 500 initial points).
    pub fn new(rig: StereoRig, pyramid: ScalePyramid) -> Self {
        Self {
            rig,
            pyramid,
            fps: 10.0,
            th_depth_baselines: 35.0,
            min_init_points: 500,
            thresholds: None,
        }
    }

    /// Depth below which a stereo point is "close" (metres).
    pub fn th_depth(&self) -> f64 {
        self.th_depth_baselines * self.rig.baseline
    }
}

/// Tracking state of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum TrackState {
    /// No map yet (not enough stereo points so far).
    NotInitialized,
    /// Tracked.
    Ok,
    /// Tracking failed; the pose reported is the last known one.
    Lost,
}

/// Milliseconds spent per component on one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrameTiming {
    /// Feature extraction (both images).
    pub extraction_ms: f64,
    /// Stereo matching.
    pub stereo_ms: f64,
    /// Tracking (motion model / reference keyframe / local map, pose optimisation).
    pub tracking_ms: f64,
    /// Local mapping without the bundle adjustment.
    pub local_map_ms: f64,
    /// Local bundle adjustment.
    pub local_ba_ms: f64,
}

/// What `track_stereo` returns.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackResult {
    /// State after this frame.
    pub state: TrackState,
    /// Camera → world pose of the left camera (last known one when lost).
    pub T_w_c: Se3,
    /// Inlier map point matches.
    pub inliers: usize,
    /// Whether a keyframe was made from this frame.
    pub keyframe: Option<KeyFrameId>,
    /// Component timings.
    pub timing: FrameTiming,
}

/// One entry of the trajectory: the pose relative to a reference keyframe, so that later
/// keyframe corrections move it (ORB-SLAM2's `mlRelativeFramePoses`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct TrajectoryEntry {
    timestamp: f64,
    reference: Option<KeyFrameId>,
    T_c_ref: Se3,
    state: TrackState,
}

/// A pose of the output trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryPose {
    /// Timestamp (seconds).
    pub timestamp: f64,
    /// Camera → world pose of the left camera.
    pub T_w_c: Se3,
    /// Tracking state of that frame (not `Ok` = the last known pose was repeated).
    pub state: TrackState,
}

/// The SLAM system.
pub struct System<E> {
    config: SlamConfig,
    extractor: E,
    map: Map,
    thresholds: MatchThresholds,
    state: TrackState,
    last_frame: Option<Frame>,
    velocity: Option<Se3>,
    reference_kf: Option<KeyFrameId>,
    last_kf_frame: usize,
    n_frames: usize,
    trajectory: Vec<TrajectoryEntry>,
    timings: Vec<FrameTiming>,
    /// Recently created map points and the keyframe count at their creation.
    recent_points: Vec<(MapPointId, u32)>,
    n_keyframes_created: u32,
    /// Culled keyframes: their spanning-tree parent and pose relative to it (`T_c_parent`),
    /// so that trajectory entries referring to them stay valid (ORB-SLAM2's `mTcp`).
    culled: BTreeMap<KeyFrameId, (KeyFrameId, Se3)>,
}

/// Placeholder extractor for callers that extract features themselves and feed
/// [`System::track_stereo_features`].
#[derive(Debug, Clone, Copy, Default)]
pub struct NoExtractor;

impl System<NoExtractor> {
    /// A system without an extractor, for precomputed features of the given descriptor kind.
    pub fn without_extractor(config: SlamConfig, kind: DescriptorKind) -> Result<Self> {
        Self::build(config, NoExtractor, kind)
    }
}

impl<E: Extractor> System<E> {
    /// A system around an extractor.
    pub fn new(config: SlamConfig, extractor: E) -> Result<Self> {
        let kind = extractor.descriptor_kind();
        Self::build(config, extractor, kind)
    }
}

impl<E> System<E> {
    fn build(config: SlamConfig, extractor: E, kind: DescriptorKind) -> Result<Self> {
        if !(config.fps.is_finite() && config.fps >= 1.0) {
            return Err(SlamError::Config {
                field: "fps",
                value: config.fps.to_string(),
                reason: "must be ≥ 1",
            });
        }
        if !(config.th_depth_baselines.is_finite() && config.th_depth_baselines > 0.0) {
            return Err(SlamError::Config {
                field: "th_depth_baselines",
                value: config.th_depth_baselines.to_string(),
                reason: "must be positive",
            });
        }
        let thresholds = config
            .thresholds
            .unwrap_or_else(|| MatchThresholds::for_kind(kind));
        Ok(Self {
            map: Map::new(config.pyramid.clone()),
            config,
            extractor,
            thresholds,
            state: TrackState::NotInitialized,
            last_frame: None,
            velocity: None,
            reference_kf: None,
            last_kf_frame: 0,
            n_frames: 0,
            trajectory: Vec::new(),
            timings: Vec::new(),
            recent_points: Vec::new(),
            n_keyframes_created: 0,
            culled: BTreeMap::new(),
        })
    }
}

impl<E: Extractor> System<E> {
    /// Tracks a rectified stereo pair. Images of another size than the rig's are a
    /// [`SlamError::BadInput`]; a frame that cannot be tracked is reported `Lost` (its pose is
    /// the last known one) and still takes a trajectory entry.
    pub fn track_stereo(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        timestamp: f64,
    ) -> Result<TrackResult> {
        let (w, h) = (
            self.config.rig.left.width as usize,
            self.config.rig.left.height as usize,
        );
        for (name, img) in [("left", left), ("right", right)] {
            if img.width() != w || img.height() != h {
                self.record_unusable_frame(timestamp);
                return Err(SlamError::BadInput(format!(
                    "frame {} ({timestamp} s): {name} image is {}x{}, the camera is {w}x{h}",
                    self.n_frames,
                    img.width(),
                    img.height()
                )));
            }
        }
        let t0 = Instant::now();
        let extracted = self
            .extractor
            .extract(left)
            .and_then(|l| Ok((l, self.extractor.extract(right)?)));
        let (fl, fr) = match extracted {
            Ok(f) => f,
            Err(e) => {
                let n = self.n_frames;
                self.record_unusable_frame(timestamp);
                return Err(SlamError::BadInput(format!(
                    "frame {n} ({timestamp} s): feature extraction: {e}"
                )));
            }
        };
        let extraction_ms = ms_since(t0);
        let mut r = self.track_stereo_features(fl, fr, Some((left, right)), timestamp)?;
        r.timing.extraction_ms = extraction_ms;
        if let Some(t) = self.timings.last_mut() {
            t.extraction_ms = extraction_ms;
        }
        Ok(r)
    }

    /// The extractor.
    pub fn extractor(&self) -> &E {
        &self.extractor
    }
}

impl<E> System<E> {
    /// Tracks a frame from already extracted left/right features. With `images` the stereo
    /// disparities are refined by SAD + parabola; without, the right keypoint's column is used.
    /// Inconsistent input (descriptor counts, image sizes) is a [`SlamError::BadInput`]; the
    /// frame still takes a trajectory entry (the last known pose, state `Lost` once tracking).
    pub fn track_stereo_features(
        &mut self,
        left: Features,
        right: Features,
        images: Option<(&GrayImage, &GrayImage)>,
        timestamp: f64,
    ) -> Result<TrackResult> {
        let index = self.n_frames;
        let mut timing = FrameTiming::default();
        let t0 = Instant::now();
        let stereo = stereo_match(
            &left.keypoints,
            &left.descriptors,
            &right.keypoints,
            &right.descriptors,
            images,
            &self.config.rig,
            &self.config.pyramid,
            &StereoOptions {
                max_descriptor_distance: self.thresholds.stereo(),
            },
        );
        let stereo = match stereo {
            Ok(s) => s,
            Err(e) => {
                self.record_unusable_frame(timestamp);
                return Err(e);
            }
        };
        self.n_frames += 1;
        let features = FrameFeatures {
            keypoints: left.keypoints,
            descriptors: left.descriptors,
            stereo,
        };
        let mut frame = Frame::new(index, timestamp, left.width, left.height, features)?;
        timing.stereo_ms = ms_since(t0);

        let t1 = Instant::now();
        let mut inliers = 0;
        let mut keyframe = None;
        if self.state == TrackState::NotInitialized {
            if let Some(kf) = self.initialize(&mut frame)? {
                keyframe = Some(kf);
                self.state = TrackState::Ok;
                inliers = frame.map_points.iter().flatten().count();
            }
            timing.tracking_ms = ms_since(t1);
        } else {
            let tracked = self.track(&mut frame)?;
            let local = if tracked {
                self.track_local_map(&mut frame)?
            } else {
                None
            };
            timing.tracking_ms = ms_since(t1);
            match local {
                Some(n) => {
                    inliers = n;
                    self.state = TrackState::Ok;
                    if let (Some(last), Some(T)) = (&self.last_frame, frame.T_c_w) {
                        self.velocity = last.T_c_w.map(|Tl| orthonormal(T.compose(&Tl.inverse())));
                    }
                    if self.need_new_keyframe(&frame, n)? {
                        let kf = self.create_keyframe(&mut frame)?;
                        keyframe = Some(kf);
                        self.local_mapping(kf, &mut timing)?;
                    }
                    // Outliers do not carry over to the next frame.
                    for (m, o) in frame.map_points.iter_mut().zip(&frame.outliers) {
                        if *o {
                            *m = None;
                        }
                    }
                }
                None => {
                    self.state = TrackState::Lost;
                    self.velocity = None;
                }
            }
        }
        // Trajectory entry.
        let T_c_w = match (self.state, frame.T_c_w) {
            (TrackState::Ok, Some(T)) => Some(T),
            _ => None,
        };
        let entry = match (T_c_w, self.reference_kf) {
            (Some(T), Some(r)) => {
                let T_w_ref = self.map.keyframe(r)?.T_w_c();
                TrajectoryEntry {
                    timestamp,
                    reference: Some(r),
                    T_c_ref: T.compose(&T_w_ref),
                    state: TrackState::Ok,
                }
            }
            _ => {
                // Repeat the last known pose (flagged).
                let mut e = self.trajectory.last().copied().unwrap_or(TrajectoryEntry {
                    timestamp,
                    reference: None,
                    T_c_ref: Se3::identity(),
                    state: self.state,
                });
                e.timestamp = timestamp;
                e.state = self.state;
                e
            }
        };
        self.trajectory.push(entry);
        self.timings.push(timing);
        if self.state == TrackState::Ok {
            self.last_frame = Some(frame);
        }
        let T_w_c = self.pose_of(&entry)?;
        Ok(TrackResult {
            state: self.state,
            T_w_c,
            inliers,
            keyframe,
            timing,
        })
    }

    /// Records a frame that could not be processed (bad input): it takes a trajectory entry
    /// with the last known pose, and tracking is lost if it was running.
    fn record_unusable_frame(&mut self, timestamp: f64) {
        self.n_frames += 1;
        if self.state == TrackState::Ok {
            self.state = TrackState::Lost;
            self.velocity = None;
        }
        let mut e = self.trajectory.last().copied().unwrap_or(TrajectoryEntry {
            timestamp,
            reference: None,
            T_c_ref: Se3::identity(),
            state: self.state,
        });
        e.timestamp = timestamp;
        e.state = self.state;
        self.trajectory.push(e);
        self.timings.push(FrameTiming::default());
    }

    /// Finishes the run (local mapping is inline, so there is nothing left to join).
    pub fn shutdown(&mut self) {}

    /// The map.
    pub fn map(&self) -> &Map {
        &self.map
    }

    /// Current tracking state.
    pub fn state(&self) -> TrackState {
        self.state
    }

    /// Number of keyframes removed by keyframe culling.
    pub fn num_culled_keyframes(&self) -> usize {
        self.culled.len()
    }

    /// Per-frame component timings.
    pub fn timings(&self) -> &[FrameTiming] {
        &self.timings
    }

    /// One pose per input frame (camera → world of the left camera), with the latest keyframe
    /// poses applied.
    pub fn trajectory(&self) -> Result<Vec<TrajectoryPose>> {
        self.trajectory
            .iter()
            .map(|e| {
                Ok(TrajectoryPose {
                    timestamp: e.timestamp,
                    T_w_c: self.pose_of(e)?,
                    state: e.state,
                })
            })
            .collect()
    }

    /// Keyframe poses (timestamp, camera → world) in id order.
    pub fn keyframe_trajectory(&self) -> Vec<(f64, Se3)> {
        self.map
            .keyframes()
            .map(|k| (k.timestamp, k.T_w_c()))
            .collect()
    }

    fn pose_of(&self, e: &TrajectoryEntry) -> Result<Se3> {
        match e.reference {
            Some(r) => Ok(self.keyframe_T_w_c(r)?.compose(&e.T_c_ref.inverse())),
            None => Ok(Se3::identity()),
        }
    }

    /// Camera → world pose of a keyframe, live or culled (through its parent chain).
    fn keyframe_T_w_c(&self, kf: KeyFrameId) -> Result<Se3> {
        let mut k = kf;
        let mut T_kf_k = Se3::identity();
        // Each step moves to the parent; the chain ends at a live keyframe.
        for _ in 0..=self.culled.len() {
            if let Ok(live) = self.map.keyframe(k) {
                return Ok(live.T_w_c().compose(&T_kf_k.inverse()));
            }
            let (parent, T_k_parent) = self.culled.get(&k).ok_or(SlamError::UnknownKeyFrame(k))?;
            T_kf_k = T_kf_k.compose(T_k_parent);
            k = *parent;
        }
        Err(SlamError::UnknownKeyFrame(kf))
    }

    fn initialize(&mut self, frame: &mut Frame) -> Result<Option<KeyFrameId>> {
        let n_stereo = frame.features.stereo.iter().flatten().count();
        if n_stereo < self.config.min_init_points {
            return Ok(None);
        }
        frame.T_c_w = Some(Se3::identity());
        let kf = self.map.add_keyframe(
            frame.index,
            frame.timestamp,
            Se3::identity(),
            frame.features.clone(),
        )?;
        for i in 0..frame.len() {
            if let Some(p_w) = frame.unproject_stereo(&self.config.rig, i) {
                let mp = self.map.add_map_point(p_w, kf, i)?;
                frame.map_points[i] = Some(mp);
            }
        }
        self.reference_kf = Some(kf);
        self.last_kf_frame = frame.index;
        self.n_keyframes_created = 1;
        Ok(Some(kf))
    }

    /// Steps 2: motion model, else reference keyframe. Returns whether the frame is tracked.
    fn track(&mut self, frame: &mut Frame) -> Result<bool> {
        if let (Some(v), Some(last)) = (self.velocity, self.last_frame.as_ref()) {
            if let Some(Tl) = last.T_c_w {
                frame.T_c_w = Some(orthonormal(v.compose(&Tl)));
                let rig = self.config.rig;
                let mut n = search_by_projection_last(
                    frame,
                    last,
                    &self.map,
                    &rig,
                    MOTION_WINDOW,
                    &self.thresholds,
                );
                if n < MIN_MOTION_MATCHES {
                    frame.map_points.iter_mut().for_each(|m| *m = None);
                    n = search_by_projection_last(
                        frame,
                        last,
                        &self.map,
                        &rig,
                        2.0 * MOTION_WINDOW,
                        &self.thresholds,
                    );
                }
                if n >= MIN_MOTION_MATCHES && self.optimize_frame(frame, true)? >= MIN_POSE_INLIERS
                {
                    return Ok(true);
                }
            }
        }
        self.track_reference_keyframe(frame)
    }

    fn track_reference_keyframe(&mut self, frame: &mut Frame) -> Result<bool> {
        let Some(r) = self.reference_kf else {
            return Ok(false);
        };
        frame.map_points.iter_mut().for_each(|m| *m = None);
        let kf = self.map.keyframe(r)?;
        let n = search_by_descriptor(frame, kf, &self.map, &self.thresholds);
        if n < MIN_REFERENCE_MATCHES {
            return Ok(false);
        }
        frame.T_c_w = Some(
            self.last_frame
                .as_ref()
                .and_then(|l| l.T_c_w)
                .unwrap_or(kf.T_c_w),
        );
        Ok(self.optimize_frame(frame, true)? >= MIN_POSE_INLIERS)
    }

    /// Pose-only optimisation of `frame` against its matched points; with `discard` the
    /// outliers lose their match. Returns the inlier count.
    fn optimize_frame(&self, frame: &mut Frame, discard: bool) -> Result<usize> {
        let Some(T) = frame.T_c_w else { return Ok(0) };
        let mut idx = Vec::new();
        let mut obs = Vec::new();
        for (i, m) in frame.map_points.iter().enumerate() {
            let Some(m) = m else { continue };
            let Ok(mp) = self.map.map_point(*m) else {
                continue;
            };
            let k = &frame.features.keypoints[i];
            let uv = Vec2::new(f64::from(k.x), f64::from(k.y));
            let measurement = match frame.features.stereo[i] {
                Some(s) => Measurement::Stereo(Vec3::new(uv.x, uv.y, s.u_right)),
                None => Measurement::Mono(uv),
            };
            idx.push(i);
            obs.push(PoseObservation {
                p_w: mp.p_w,
                measurement,
                information: self.map.pyramid.inv_sigma2(u32::from(k.octave)),
            });
        }
        let res = optimize_pose(&self.config.rig, &T, &obs, &PoseOptOptions::default());
        frame.T_c_w = Some(orthonormal(res.T_c_w));
        frame.outliers.iter_mut().for_each(|o| *o = false);
        for (&i, &inl) in idx.iter().zip(&res.inliers) {
            if !inl {
                if discard {
                    frame.map_points[i] = None;
                } else {
                    frame.outliers[i] = true;
                }
            }
        }
        Ok(res.num_inliers)
    }

    /// Step 3; returns the inlier count on success.
    fn track_local_map(&mut self, frame: &mut Frame) -> Result<Option<usize>> {
        let Some(T) = frame.T_c_w else {
            return Ok(None);
        };
        // Local keyframes: observers of the frame's points, weighted by shared points.
        let mut counts: BTreeMap<KeyFrameId, usize> = BTreeMap::new();
        for m in frame.map_points.iter().flatten() {
            if let Ok(mp) = self.map.map_point(*m) {
                for &k in mp.observations().keys() {
                    *counts.entry(k).or_insert(0) += 1;
                }
            }
        }
        if counts.is_empty() {
            return Ok(None);
        }
        let mut local: BTreeSet<KeyFrameId> = counts.keys().copied().collect();
        let direct: Vec<KeyFrameId> = local.iter().copied().collect();
        for k in direct {
            if local.len() >= MAX_LOCAL_KEYFRAMES {
                break;
            }
            let kf = self.map.keyframe(k)?;
            local.extend(kf.best_covisibles(LOCAL_COVISIBLES));
            local.extend(kf.children().iter().copied());
            local.extend(kf.parent());
        }
        if let Some((&best, _)) = counts.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))) {
            self.reference_kf = Some(best);
        }
        // Local points not yet matched, with their projections.
        let matched: BTreeSet<MapPointId> = frame.map_points.iter().flatten().copied().collect();
        for m in &matched {
            if let Ok(p) = self.map.map_point_mut(*m) {
                p.visible += 1;
            }
        }
        let mut seen: BTreeSet<MapPointId> = BTreeSet::new();
        let mut candidates: Vec<(MapPointId, Projection)> = Vec::new();
        for &k in &local {
            let Ok(kf) = self.map.keyframe(k) else {
                continue;
            };
            for m in kf.map_points().iter().flatten() {
                if matched.contains(m) || !seen.insert(*m) {
                    continue;
                }
                let Ok(mp) = self.map.map_point(*m) else {
                    continue;
                };
                if let Some(p) = project_in_frustum(&self.map, mp, &T, &self.config.rig) {
                    candidates.push((*m, p));
                }
            }
        }
        for (m, _) in &candidates {
            if let Ok(p) = self.map.map_point_mut(*m) {
                p.visible += 1;
            }
        }
        search_local_points(
            frame,
            &self.map,
            &candidates,
            LOCAL_MAP_WINDOW,
            &self.thresholds,
        );
        let _ = self.optimize_frame(frame, false)?;
        let mut inliers = 0;
        for (m, &o) in frame.map_points.iter().zip(&frame.outliers) {
            if let (Some(m), false) = (m, o) {
                if let Ok(p) = self.map.map_point_mut(*m) {
                    p.found += 1;
                    if p.num_observations() > 0 {
                        inliers += 1;
                    }
                }
            }
        }
        Ok((inliers >= MIN_LOCAL_MAP_INLIERS).then_some(inliers))
    }

    fn need_new_keyframe(&self, frame: &Frame, inliers: usize) -> Result<bool> {
        let n_kfs = self.map.num_keyframes();
        let min_obs = if n_kfs <= 2 { 2 } else { 3 };
        let n_ref = match self.reference_kf {
            Some(r) => self.map.keyframe(r)?.tracked_points(&self.map, min_obs),
            None => 0,
        };
        let th_depth = self.config.th_depth();
        let (mut tracked_close, mut untracked_close) = (0, 0);
        for (i, s) in frame.features.stereo.iter().enumerate() {
            if s.is_some_and(|s| s.depth > 0.0 && s.depth < th_depth) {
                if frame.map_points[i].is_some() && !frame.outliers[i] {
                    tracked_close += 1;
                } else {
                    untracked_close += 1;
                }
            }
        }
        let need_close = tracked_close < CLOSE_TRACKED_MAX && untracked_close > CLOSE_UNTRACKED_MIN;
        let since = frame.index.saturating_sub(self.last_kf_frame);
        let max_frames = self.config.fps as usize;
        let inl = inliers as f64;
        // ORB-SLAM2: mMinFrames = 0, and local mapping (inline) is always idle.
        let c1a = since >= max_frames;
        let c1b = true;
        let c1c = inl < WEAK_RATIO * n_ref as f64 || need_close;
        let c2 = (inl < REF_RATIO * n_ref as f64 || need_close) && inliers > MIN_KF_INLIERS;
        Ok((c1a || c1b || c1c) && c2)
    }

    fn create_keyframe(&mut self, frame: &mut Frame) -> Result<KeyFrameId> {
        let T = frame
            .T_c_w
            .ok_or_else(|| SlamError::InvalidProblem("keyframe from an untracked frame".into()))?;
        let kf = self
            .map
            .add_keyframe(frame.index, frame.timestamp, T, frame.features.clone())?;
        self.n_keyframes_created += 1;
        // Observations of the tracked points.
        for i in 0..frame.len() {
            if frame.outliers[i] {
                continue;
            }
            if let Some(m) = frame.map_points[i] {
                if self.map.contains_point(m) {
                    self.map.add_observation(kf, i, m)?;
                    self.map.update_normal_and_depth(m)?;
                    self.map.compute_descriptor(m)?;
                }
            }
        }
        // New points from close stereo keypoints, nearest first.
        let mut by_depth: Vec<(f64, usize)> = frame
            .features
            .stereo
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.map(|s| (s.depth, i)))
            .collect();
        by_depth.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let th_depth = self.config.th_depth();
        let mut n_points = 0;
        for (depth, i) in by_depth {
            let has_point = frame.map_points[i]
                .filter(|_| !frame.outliers[i])
                .is_some_and(|m| self.map.contains_point(m));
            if !has_point {
                if let Some(p_w) = frame.unproject_stereo(&self.config.rig, i) {
                    let m = self.map.add_map_point(p_w, kf, i)?;
                    frame.map_points[i] = Some(m);
                    frame.outliers[i] = false;
                    self.recent_points.push((m, self.n_keyframes_created));
                }
            }
            n_points += 1;
            if depth > th_depth && n_points > MIN_NEW_CLOSE_POINTS {
                break;
            }
        }
        self.reference_kf = Some(kf);
        self.last_kf_frame = frame.index;
        Ok(kf)
    }

    fn local_mapping(&mut self, kf: KeyFrameId, timing: &mut FrameTiming) -> Result<()> {
        let t0 = Instant::now();
        self.map.update_connections(kf)?;
        self.cull_recent_points()?;
        self.create_new_map_points(kf)?;
        timing.local_map_ms = ms_since(t0);
        let t1 = Instant::now();
        if self.map.num_keyframes() > 2 {
            self.local_bundle_adjustment(kf)?;
        }
        timing.local_ba_ms = ms_since(t1);
        let t2 = Instant::now();
        self.cull_keyframes(kf)?;
        timing.local_map_ms += ms_since(t2);
        Ok(())
    }

    /// New map points between the new keyframe and its best covisibles (see
    /// [`crate::triangulation`]).
    fn create_new_map_points(&mut self, kf: KeyFrameId) -> Result<()> {
        let created = crate::triangulation::create_new_map_points(
            &mut self.map,
            kf,
            &self.config.rig,
            &self.thresholds,
        )?;
        let now = self.n_keyframes_created;
        self.recent_points
            .extend(created.into_iter().map(|m| (m, now)));
        Ok(())
    }

    /// ORB-SLAM2 `KeyFrameCulling` (stereo): a covisible keyframe of `kf` (never keyframe 0 or
    /// `kf` itself) is erased when more than 90 % of its close map points (depth < 35 b) are
    /// seen by at least 3 other keyframes at the same or a finer octave (≤ its octave + 1).
    fn cull_keyframes(&mut self, kf: KeyFrameId) -> Result<()> {
        let th_depth = self.config.th_depth();
        let candidates: Vec<KeyFrameId> = self
            .map
            .keyframe(kf)?
            .covisibles()
            .iter()
            .map(|&(k, _)| k)
            .filter(|&k| k.0 != 0 && k != kf)
            .collect();
        for k in candidates {
            let Ok(key) = self.map.keyframe(k) else {
                continue;
            };
            let (mut n_points, mut redundant) = (0usize, 0usize);
            for (i, m) in key.map_points().iter().enumerate() {
                let Some(m) = m else { continue };
                if !key.features.stereo[i].is_some_and(|s| s.depth > 0.0 && s.depth < th_depth) {
                    continue;
                }
                let Ok(mp) = self.map.map_point(*m) else {
                    continue;
                };
                n_points += 1;
                if mp.num_observations() <= REDUNDANT_OBSERVERS {
                    continue;
                }
                let level = key.features.keypoints[i].octave;
                let mut observers = 0;
                for (&o, &j) in mp.observations() {
                    if o == k {
                        continue;
                    }
                    let okf = self.map.keyframe(o)?;
                    if okf.features.keypoints[j].octave <= level.saturating_add(1) {
                        observers += 1;
                        if observers >= REDUNDANT_OBSERVERS {
                            break;
                        }
                    }
                }
                if observers >= REDUNDANT_OBSERVERS {
                    redundant += 1;
                }
            }
            if n_points > 0 && redundant as f64 > REDUNDANT_RATIO * n_points as f64 {
                let key = self.map.keyframe(k)?;
                if let Some(parent) = key.parent() {
                    let T_c_parent = key.T_c_w.compose(&self.map.keyframe(parent)?.T_w_c());
                    self.culled.insert(k, (parent, T_c_parent));
                    if self.reference_kf == Some(k) {
                        self.reference_kf = Some(kf);
                    }
                    self.map.erase_keyframe(k)?;
                }
            }
        }
        Ok(())
    }

    fn cull_recent_points(&mut self) -> Result<()> {
        let now = self.n_keyframes_created;
        let mut keep = Vec::with_capacity(self.recent_points.len());
        for &(m, created) in &self.recent_points {
            let Ok(p) = self.map.map_point(m) else {
                continue;
            };
            let age = now.saturating_sub(created);
            if p.found_ratio() < MIN_FOUND_RATIO
                || (age >= CULL_AFTER_KFS && p.num_observations() < 2)
            {
                self.map.erase_map_point(m)?;
            } else if age < RECENT_KFS {
                keep.push((m, created));
            }
        }
        self.recent_points = keep;
        Ok(())
    }

    fn local_bundle_adjustment(&mut self, kf: KeyFrameId) -> Result<()> {
        let mut local: Vec<KeyFrameId> = vec![kf];
        local.extend(self.map.keyframe(kf)?.covisibles().iter().map(|&(k, _)| k));
        local.sort();
        let local_set: BTreeSet<KeyFrameId> = local.iter().copied().collect();
        let mut points: BTreeSet<MapPointId> = BTreeSet::new();
        for &k in &local {
            points.extend(self.map.keyframe(k)?.map_points().iter().flatten().copied());
        }
        let mut fixed: BTreeSet<KeyFrameId> = BTreeSet::new();
        for m in &points {
            for &k in self.map.map_point(*m)?.observations().keys() {
                if !local_set.contains(&k) {
                    fixed.insert(k);
                }
            }
        }
        let mut pose_ids: Vec<KeyFrameId> = local.clone();
        pose_ids.extend(fixed.iter().copied());
        let pose_index: BTreeMap<KeyFrameId, usize> =
            pose_ids.iter().enumerate().map(|(i, &k)| (k, i)).collect();
        let mut pose_fixed: Vec<bool> = pose_ids
            .iter()
            .map(|k| fixed.contains(k) || k.0 == 0)
            .collect();
        if !pose_fixed.iter().any(|&f| f) {
            // Gauge: hold the oldest local keyframe.
            pose_fixed[0] = true;
        }
        let mut problem = BaProblem {
            rig: self.config.rig,
            poses: Vec::with_capacity(pose_ids.len()),
            pose_fixed,
            points: Vec::with_capacity(points.len()),
            observations: Vec::new(),
        };
        for k in &pose_ids {
            problem.poses.push(self.map.keyframe(*k)?.T_c_w);
        }
        let point_ids: Vec<MapPointId> = points.iter().copied().collect();
        let mut obs_keys: Vec<(KeyFrameId, MapPointId)> = Vec::new();
        for (j, m) in point_ids.iter().enumerate() {
            let mp = self.map.map_point(*m)?;
            problem.points.push(mp.p_w);
            for (&k, &i) in mp.observations() {
                let Some(&pi) = pose_index.get(&k) else {
                    continue;
                };
                let kfr = self.map.keyframe(k)?;
                let kp = &kfr.features.keypoints[i];
                let uv = Vec2::new(f64::from(kp.x), f64::from(kp.y));
                let measurement = match kfr.features.stereo[i] {
                    Some(s) => Measurement::Stereo(Vec3::new(uv.x, uv.y, s.u_right)),
                    None => Measurement::Mono(uv),
                };
                problem.observations.push(BaObservation::new(
                    pi,
                    j,
                    measurement,
                    self.map.pyramid.inv_sigma2(u32::from(kp.octave)),
                ));
                obs_keys.push((k, *m));
            }
        }
        bundle_adjust(
            &mut problem,
            &BaOptions {
                max_iterations: LBA_ROBUST_ITERATIONS,
                ..BaOptions::default()
            },
        )?;
        let is_outlier = |problem: &BaProblem, k: usize| {
            let o = &problem.observations[k];
            problem
                .chi2(k)
                .is_none_or(|c| c > o.measurement.chi2_threshold())
        };
        for k in 0..problem.observations.len() {
            if is_outlier(&problem, k) {
                problem.observations[k].active = false;
            }
            problem.observations[k].robust = false;
        }
        bundle_adjust(
            &mut problem,
            &BaOptions {
                max_iterations: LBA_REFINE_ITERATIONS,
                ..BaOptions::default()
            },
        )?;
        for (i, k) in pose_ids.iter().enumerate() {
            if !problem.pose_fixed[i] {
                self.map.keyframe_mut(*k)?.T_c_w = orthonormal(problem.poses[i]);
            }
        }
        for (j, m) in point_ids.iter().enumerate() {
            if let Ok(p) = self.map.map_point_mut(*m) {
                p.p_w = problem.points[j];
            }
        }
        for (k, &(kf, m)) in obs_keys.iter().enumerate() {
            if is_outlier(&problem, k) && self.map.contains_point(m) {
                self.map.erase_observation(kf, m)?;
            }
        }
        for m in &point_ids {
            if self.map.contains_point(*m) {
                self.map.update_normal_and_depth(*m)?;
            }
        }
        Ok(())
    }
}

/// Re-orthonormalises the rotation: products of poses (the motion model `V · T`) accumulate
/// rounding that the velocity would otherwise amplify frame after frame.
fn orthonormal(T: Se3) -> Se3 {
    Se3::new(
        ssp_geometry::so3::orthonormalize(&T.rotation),
        T.translation,
    )
}

/// Milliseconds since `t`.
fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
