//! Tracking (ORB-SLAM2's `Tracking`): the per-frame work of [`crate::System`] for a stereo
//! camera; the monocular variant is [`mono`].
//!
//! Per frame: extract features in both images and match them along the rows
//! ([`crate::frame`], [`crate::StereoMatching::Descriptors`]), or extract the left image only and
//! find its keypoints in the right image by correlation along the row ([`crate::stereo_rows`],
//! [`crate::StereoMatching::Rows`]), then
//! 1. **initialise** from the first frame with at least `min_init_points` stereo keypoints: it
//!    becomes keyframe 0 at the world origin and each stereo keypoint a map point;
//! 2. **track** with the constant-velocity model `T_c_w ≈ V · T_c_w,last`,
//!    `V = T_c_w,last · T_w_c,last−1`, by projection-guided matching (window 7 px, doubled when
//!    fewer than 20 matches) and pose-only optimisation; if that fails (or without a velocity),
//!    fall back on the **reference keyframe** (descriptor matching with Lowe's ratio 0.7, pose
//!    of the last frame as the initial guess; when that optimisation keeps fewer than 10
//!    inliers, EPnP inside RANSAC on the same matches, an extension of ORB-SLAM2 for
//!    descriptors whose unguided matches are mostly wrong,
//!    [`crate::relocalisation::pose_from_matches`]; when the ratio test leaves fewer than 15
//!    matches or that fails too, the map points of the reference keyframe and of the last
//!    frame that are mutual nearest neighbours of the frame's keypoints within `TH_LOW`,
//!    [`crate::matcher::search_by_mutual_nearest`], go to EPnP inside RANSAC: another
//!    extension, for repeated structure where the ratio test drops right matches);
//! 3. **track the local map**: local keyframes = the keyframes observing the frame's points
//!    plus their 10 best covisibles (at most 80), local points = their map points; project,
//!    match, optimise again; tracking succeeds with ≥ 30 inliers (ORB-SLAM2);
//! 4. **keyframe decision** (ORB-SLAM2 stereo): with `n_ref` = points of the reference keyframe
//!    with ≥ 3 observations (2 while the map has ≤ 2 keyframes; a stereo observation counts 2), "need close" = tracked close points < 100
//!    and untracked close points > 70; insert when
//!    `(frames since last KF ≥ max_frames ∨ frames since last KF ≥ min_frames ∨ inliers <
//!    0.25 n_ref ∨ need close) ∧ (inliers < 0.75 n_ref ∨ need close) ∧ inliers > 15`
//!    (local mapping is always idle in the inline mode, so the second clause of c1 holds;
//!    in the threaded mode it is the mapper's idle flag, see [`crate::system`]; by default each
//!    stereo frame waits for an idle mapper before it is tracked,
//!    [`crate::SlamConfig::wait_for_mapper`]). The counts 500 (initialisation) and 100 and 70
//!    (close points) scale with the frame's keypoints for learned extractors
//!    ([`crate::SlamConfig::threshold_feature_count`]);
//! 5. **new keyframe**: its matched points gain an observation; its close stereo keypoints
//!    (depth < 35 b) without a point become new map points, sorted by depth, at least 100;
//!
//! Each frame, tracked or not, takes one trajectory entry: a frame that cannot be tracked (or
//! is unusable: wrong image size, failed extraction) repeats the last known pose with state
//! `Lost` (or `NotInitialized` before the map exists), which callers flag in their statistics.
//! A frame bit-identical to the last tracked one (same keypoints and descriptors: a frozen
//! camera, since real sensor noise never repeats) is flagged `Lost` as well. The velocity is
//! kept over lost frames: the next frame is predicted with `V^k`, k = frames since the last
//! tracked one (at most 3), and the velocity after a gap is `exp(log(Δ)/k)`.
//!
//! A lost frame goes first to the back end's recovery when there is one ([`crate::recovery`]:
//! bag-of-words relocalisation, then the motion-model prediction over the outage); each new
//! keyframe is handed to local mapping and the back end ([`crate::system`]).

pub(crate) mod mono;

use crate::config::StereoMatching;
use crate::contention::LockRole;
use crate::descriptor::Keypoint;
use crate::frame::{stereo_match, Frame, StereoOptions};
use crate::loop_closing::thread::LoopClosingThread;
use crate::loop_closing::BackEnd;
use crate::map::{FrameFeatures, KeyFrameId, Map, MapPointId, StereoMatch};
use crate::matcher::{
    project_in_frustum, search_by_descriptor, search_by_mutual_nearest, search_by_projection_last,
    search_local_points, Projection,
};
use crate::shared::{ms_since, MapState, NewKeyFrame};
use crate::stereo_rows::{stereo_by_rows, swap_evidence, RowStereoOptions};
use crate::system::{pose_of, FrameTiming, System, TrackResult, TrackState, TrajectoryEntry};
use crate::{Result, SlamError};
use rand::SeedableRng;
use ssp_features::{Extractor, Features, GrayImage};
use ssp_geometry::se3::orthonormal;
use ssp_geometry::Se3;
use std::collections::{BTreeMap, BTreeSet};
use std::ops::{Deref, DerefMut};
use std::sync::atomic::Ordering;
use std::sync::{Arc, MutexGuard};
use std::time::Instant;

/// Stereo frames matching fewer than this fraction of their keypoints are checked for exchanged
/// images (a frame in the right order matches 60–70 % on the rendered KITTI path).
pub const SWAP_CHECK_BELOW: f64 = 0.3;
/// Fewer keypoints than this: no swap check (too little evidence either way).
const SWAP_CHECK_MIN_KEYPOINTS: usize = 50;
/// Keypoints the swap check searches both ways.
const SWAP_CHECK_SAMPLE: usize = 200;

/// Grey-level standard deviation (of 255) below which an image is blank: a lens cap, a black
/// or saturated frame (its sensor noise alone). Textured street images have 20–60; a dark
/// but real night frame a few.
pub const BLANK_STD_GREY_LEVELS: f64 = 2.0;

/// The grey-level standard deviation of `image` (of 255) if it is below
/// [`BLANK_STD_GREY_LEVELS`]: the image is blank. One pass, summed in f64 per row.
pub fn blank_std_dev(image: &GrayImage) -> Option<f64> {
    let data = image.data();
    if data.is_empty() {
        return None;
    }
    let (mut sum, mut sum2) = (0.0f64, 0.0f64);
    for row in data.chunks(image.width().max(1)) {
        let (s, s2) = row
            .iter()
            .fold((0.0f32, 0.0f32), |(s, s2), &v| (s + v, s2 + v * v));
        sum += f64::from(s);
        sum2 += f64::from(s2);
    }
    let n = data.len() as f64;
    let mean = sum / n;
    let sd = ((sum2 / n - mean * mean).max(0.0)).sqrt() * 255.0;
    (sd < BLANK_STD_GREY_LEVELS).then_some(sd)
}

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
/// A local-map inlier count below this fraction of the last frame's tracked points triggers a
/// second tracking attempt from the reference keyframe (not in ORB-SLAM2; see `is_weak`).
const WEAK_TRACK_RATIO: f64 = 0.3;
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
/// Keyframes that may wait for a busy mapper before the tracker stops inserting (ORB-SLAM2
/// `NeedNewKeyFrame`, stereo: `KeyframesInQueue() < 3`).
const MAX_QUEUED_KEYFRAMES: usize = 3;
/// Most frames since the last tracked one over which the constant-velocity model predicts
/// (after an unusable, black or frozen frame); beyond, the reference keyframe is used. Our
/// choice: 3 frames = 0.3 s at KITTI's 10 Hz (ORB-SLAM2 drops the velocity when lost).
const MAX_MOTION_GAP: usize = 3;
/// Minimum new close points per keyframe (ORB-SLAM2 `CreateNewKeyFrame`: 100).
const MIN_NEW_CLOSE_POINTS: usize = 100;
/// Motion-model projection window in the monocular mode (ORB-SLAM2 `TrackWithMotionModel`:
/// th = 15 for monocular, 7 for stereo).
const MOTION_WINDOW_MONO: f64 = 15.0;
/// Local-map inliers, as a fraction of the last frame's tracked points, below which a
/// monocular frame is tracked a second time from the reference keyframe (stereo:
/// [`WEAK_TRACK_RATIO`] = 0.3; not in ORB-SLAM2). A monocular frame sees fewer, less certain
/// points, and a wrong motion-model pose keeps more of them: on the half-resolution `loop`
/// (docs/RESULTS.md, "Session 5") the first frame of the fourth turn (true yaw +6.9°) converged
/// to −3° with 60 inliers against the last frame's 115 (52 %), kept tracking on that wrong pose
/// and was lost for 43 frames; 0.6, 0.7 and 0.8 all track the whole sequence.
const WEAK_TRACK_RATIO_MONO: f64 = 0.7;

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
        self.check_stereo_images(left, right, timestamp)?;
        let t0 = Instant::now();
        let one_pass = matches!(self.config.stereo_matching, StereoMatching::Rows(_));
        let extracted = self
            .extractor
            .extract(left)
            .and_then(|l| {
                let r = if one_pass {
                    None
                } else {
                    Some(self.extractor.extract(right)?)
                };
                Ok((l, r))
            })
            .map_err(|e| e.to_string());
        let extraction_ms = ms_since(t0);
        self.finish_stereo(left, right, extracted, extraction_ms, timestamp)
    }
}

impl<E> System<E> {
    /// [`System::track_stereo`] for features extracted outside the system, e.g. by a pipeline
    /// that extracts frame t+1 while frame t is tracked: `features` is what the extractor
    /// returned for the left image and, for [`StereoMatching::Descriptors`], the right one (its
    /// error as text; [`StereoMatching::Rows`] needs no right features and ignores them),
    /// `extraction_ms` the time it took. The images are checked against the rig and give the
    /// disparities as in `track_stereo`.
    pub fn track_stereo_extracted(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        features: std::result::Result<(Features, Option<Features>), String>,
        extraction_ms: f64,
        timestamp: f64,
    ) -> Result<TrackResult> {
        self.check_stereo_images(left, right, timestamp)?;
        self.finish_stereo(left, right, features, extraction_ms, timestamp)
    }

    /// Images of another size than the rig's: a trajectory entry and a [`SlamError::BadInput`].
    fn check_stereo_images(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        timestamp: f64,
    ) -> Result<()> {
        let (w, h) = (
            self.config.rig.left.width as usize,
            self.config.rig.left.height as usize,
        );
        for (name, img) in [("left", left), ("right", right)] {
            if img.width() != w || img.height() != h {
                self.record_unusable_frame(timestamp)?;
                return Err(SlamError::BadInput(format!(
                    "frame {} ({timestamp} s): {name} image is {}x{}, the camera is {w}x{h}",
                    self.n_frames - 1,
                    img.width(),
                    img.height()
                )));
            }
        }
        // A blank right image only leaves the frame without stereo depths; a blank left one
        // has no features at all (ORB finds none; a network finds noise).
        self.check_not_blank(left, "left image", timestamp)
    }

    /// An image without texture ([`blank_std_dev`]) is unusable: a trajectory entry and a
    /// [`SlamError::BadInput`] naming it.
    pub(crate) fn check_not_blank(
        &mut self,
        image: &GrayImage,
        name: &str,
        timestamp: f64,
    ) -> Result<()> {
        if let Some(sd) = blank_std_dev(image) {
            let n = self.n_frames;
            self.record_unusable_frame(timestamp)?;
            return Err(SlamError::BadInput(format!(
                "frame {n} ({timestamp} s): the {name} is blank (grey-level standard \
                 deviation {sd:.2} < {BLANK_STD_GREY_LEVELS}): no features to track"
            )));
        }
        Ok(())
    }

    fn finish_stereo(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
        features: std::result::Result<(Features, Option<Features>), String>,
        extraction_ms: f64,
        timestamp: f64,
    ) -> Result<TrackResult> {
        let (fl, fr) = match features {
            Ok(f) => f,
            Err(e) => return Err(self.extraction_failed(&e, timestamp)?),
        };
        let r = match (self.config.stereo_matching, fr) {
            (StereoMatching::Rows(options), _) => {
                self.track_stereo_rows(fl, (left, right), &options, timestamp)?
            }
            (StereoMatching::Descriptors, Some(fr)) => {
                self.track_stereo_features(fl, fr, Some((left, right)), timestamp)?
            }
            (StereoMatching::Descriptors, None) => {
                let why = "descriptor stereo matching needs the right image's features";
                return Err(self.extraction_failed(why, timestamp)?);
            }
        };
        Ok(self.with_extraction_ms(r, extraction_ms))
    }

    /// A frame whose extraction failed: it takes a trajectory entry; the error to return.
    pub(crate) fn extraction_failed(&mut self, why: &str, timestamp: f64) -> Result<SlamError> {
        let n = self.n_frames;
        self.record_unusable_frame(timestamp)?;
        Ok(SlamError::BadInput(format!(
            "frame {n} ({timestamp} s): feature extraction: {why}"
        )))
    }

    /// The tracked frame's result and timing row with the extraction time filled in.
    pub(crate) fn with_extraction_ms(&mut self, mut r: TrackResult, ms: f64) -> TrackResult {
        r.timing.extraction_ms = ms;
        if let Some(t) = self.timings.last_mut() {
            t.extraction_ms = ms;
        }
        r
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
        self.check_mapper()?;
        let left = self.semantic_filter(left);
        let timing = FrameTiming::default();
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
        if let (Ok(matches), Some(images)) = (&stereo, images) {
            self.check_not_swapped(&left.keypoints, matches, images, timestamp)?;
        }
        self.track_with_stereo(left, stereo, t0, timing, timestamp)
    }

    /// Tracks a frame whose left keypoints are found in the right image by correlation along
    /// the rectified row ([`crate::stereo_rows`]): one extraction per stereo frame.
    pub fn track_stereo_rows(
        &mut self,
        left: Features,
        images: (&GrayImage, &GrayImage),
        options: &RowStereoOptions,
        timestamp: f64,
    ) -> Result<TrackResult> {
        self.check_mapper()?;
        let left = self.semantic_filter(left);
        let timing = FrameTiming::default();
        let t0 = Instant::now();
        let stereo = stereo_by_rows(
            &left.keypoints,
            images.0,
            images.1,
            &self.config.rig,
            options,
        );
        if let Ok(matches) = &stereo {
            self.check_not_swapped(&left.keypoints, matches, images, timestamp)?;
        }
        self.track_with_stereo(left, stereo, t0, timing, timestamp)
    }

    /// A stereo frame with few matches ([`SWAP_CHECK_BELOW`] of its keypoints) is checked for
    /// exchanged images ([`crate::stereo_rows::swap_evidence`], 200 keypoints both ways): an
    /// exchanged pair is unusable (its "depths" would put every new point behind the rig and
    /// its pose a baseline off), a trajectory entry and a [`SlamError::BadInput`] saying so.
    fn check_not_swapped(
        &mut self,
        keypoints: &[Keypoint],
        matches: &[Option<StereoMatch>],
        images: (&GrayImage, &GrayImage),
        timestamp: f64,
    ) -> Result<()> {
        let matched = matches.iter().flatten().count();
        if keypoints.len() < SWAP_CHECK_MIN_KEYPOINTS
            || matched as f64 >= SWAP_CHECK_BELOW * keypoints.len() as f64
        {
            return Ok(());
        }
        let e = swap_evidence(
            keypoints,
            images.0,
            images.1,
            &self.config.rig,
            &RowStereoOptions::default(),
            SWAP_CHECK_SAMPLE,
        )?;
        tracing::debug!(
            frame = self.n_frames,
            matched,
            keypoints = keypoints.len(),
            ?e,
            "swap check"
        );
        if e.swapped() {
            let n = self.n_frames;
            self.record_unusable_frame(timestamp)?;
            return Err(SlamError::BadInput(format!(
                "frame {n} ({timestamp} s): the stereo pair looks exchanged (left and right \
                 images swapped): of its {} strongest keypoints {} match the right image at a \
                 negative disparity and {} at a positive one; check the camera order",
                e.sampled, e.mirrored, e.forward
            )));
        }
        Ok(())
    }

    /// The frame of left features with their stereo matches, tracked.
    fn track_with_stereo(
        &mut self,
        left: Features,
        stereo: Result<Vec<Option<StereoMatch>>>,
        t0: Instant,
        mut timing: FrameTiming,
        timestamp: f64,
    ) -> Result<TrackResult> {
        let index = self.n_frames;
        let stereo = match stereo {
            Ok(s) => s,
            Err(e) => {
                self.record_unusable_frame(timestamp)?;
                return Err(e);
            }
        };
        let features = FrameFeatures {
            keypoints: left.keypoints,
            descriptors: left.descriptors,
            stereo,
        };
        let frame = match Frame::new(index, timestamp, left.width, left.height, features) {
            Ok(f) => f,
            Err(e) => {
                self.record_unusable_frame(timestamp)?;
                return Err(e);
            }
        };
        self.n_frames += 1;
        timing.stereo_ms = ms_since(t0);
        self.track_frame(frame, timing, timestamp)
    }

    /// Tracks a built frame (stereo or monocular): initialisation, tracking, keyframe
    /// decision, local mapping hand-over, back end and the trajectory entry.
    fn track_frame(
        &mut self,
        mut frame: Frame,
        mut timing: FrameTiming,
        timestamp: f64,
    ) -> Result<TrackResult> {
        let index = frame.index;
        let shared = Arc::clone(&self.shared);
        if self.config.wait_for_mapper && !self.config.monocular {
            // Backpressure (stereo, offline): the frame is tracked on the map local mapping
            // leaves, never on a half-processed one; mapping meanwhile overlapped the
            // extraction of this frame (the application's pipeline).
            if self.mapper.is_some() && !self.shared.flags.accept_keyframes.load(Ordering::SeqCst) {
                let waited = self.wait_for_idle_mapper();
                self.mapper_waits.0 += 1;
                self.mapper_waits.1 += waited;
            }
        } else {
            self.wait_for_deferred_keyframe();
        }
        let t1 = Instant::now();
        let mut inliers = 0;
        let mut keyframes: Vec<NewKeyFrame> = Vec::new();
        let mut tracked_ref: Option<(KeyFrameId, Se3)> = None;
        {
            let mut st = shared.lock_as(LockRole::Tracking)?;
            // The mapper may have culled the reference keyframe: use its live ancestor.
            self.reference_kf = self.reference_kf.and_then(|r| st.live_keyframe(r));
            // The loop-closing thread moved the map since the last frame: re-read the last
            // frame's pose from its reference keyframe (ORB-SLAM2 `UpdateLastFrame`).
            let corrections = self.shared.flags.corrections.load(Ordering::SeqCst);
            if corrections != self.seen_corrections {
                self.seen_corrections = corrections;
                if let Some(last) = self.last_frame.as_mut() {
                    if let Some(e) = self.trajectory.get(last.index) {
                        if e.state == TrackState::Ok && e.reference.is_some() {
                            last.T_c_w = Some(orthonormal(pose_of(&st, e)?.inverse()));
                        }
                    }
                }
            }
            if self.state == TrackState::NotInitialized && self.config.monocular {
                keyframes = self.initialize_mono(&mut st, &mut frame)?;
                if !keyframes.is_empty() {
                    self.keyframe_deferred = true;
                    self.state = TrackState::Ok;
                    inliers = frame.map_points.iter().flatten().count();
                }
                timing.tracking_ms = ms_since(t1);
            } else if self.state == TrackState::NotInitialized {
                if let Some(kf) = self.initialize(&mut st, &mut frame)? {
                    keyframes.push(NewKeyFrame {
                        kf,
                        seq: st.n_keyframes_created,
                        frame: index,
                    });
                    self.state = TrackState::Ok;
                    inliers = frame.map_points.iter().flatten().count();
                }
                timing.tracking_ms = ms_since(t1);
            } else {
                // A bit-identical repeat of the last tracked image carries no pose information
                // (a real camera's noise never repeats): flag it lost, keep the motion model.
                let frozen = is_repeat(&frame, self.last_frame.as_ref());
                let recovered = !frozen
                    && self.state == TrackState::Lost
                    && match back_end_mut(&mut self.back_end, &self.loop_thread)? {
                        Some(mut b) => {
                            let r = self.reference_kf;
                            b.recover(&mut frame, &st.map, r, &self.config.rig, &self.thresholds)?
                        }
                        None => false,
                    };
                let tracked = !frozen && (recovered || self.track(&st, &mut frame)?);
                let mut local = if tracked {
                    self.track_local_map(&mut st, &mut frame)?
                } else {
                    None
                };
                let weak_ratio = if self.config.monocular {
                    WEAK_TRACK_RATIO_MONO
                } else {
                    WEAK_TRACK_RATIO
                };
                if tracked && is_weak(local, self.last_frame.as_ref(), weak_ratio) {
                    // Second opinion (an extension of ORB-SLAM2): when the local map rejects
                    // the motion-model pose, or keeps far fewer inliers than the last frame
                    // had, the frame is tracked again from the reference keyframe (descriptor
                    // matching without a position prior, starting at the last frame's pose)
                    // and the hypothesis with more local-map inliers is kept. It catches an
                    // abrupt change of angular velocity (a turn that starts or ends at once),
                    // where the motion model extrapolates the old rotation, its window holds
                    // the wrong keypoints and the pose converges near the wrong prediction:
                    // on the synthetic `loop` sequence that cost 14–17° of yaw at each corner
                    // and a lost frame. The frame's local points count twice in `visible`.
                    // The monocular mode asks for it sooner (`WEAK_TRACK_RATIO_MONO`).
                    let mut retry = frame.clone();
                    let alternative = if self.track_reference_keyframe(&st, &mut retry)? {
                        self.track_local_map(&mut st, &mut retry)?
                    } else {
                        None
                    };
                    if alternative.unwrap_or(0) > local.unwrap_or(0) {
                        frame = retry;
                        local = alternative;
                    }
                }
                timing.tracking_ms = ms_since(t1);
                match local {
                    Some(n) => {
                        inliers = n;
                        self.state = TrackState::Ok;
                        if let Some(mut b) = back_end_mut(&mut self.back_end, &self.loop_thread)? {
                            b.on_tracked();
                        }
                        if let (Some(last), Some(T)) = (&self.last_frame, frame.T_c_w) {
                            // Per-frame velocity, also across untracked frames in between.
                            let gap = index.saturating_sub(last.index);
                            self.velocity = last.T_c_w.map(|Tl| {
                                orthonormal(velocity_root(T.compose(&Tl.inverse()), gap))
                            });
                        }
                        let need = if self.config.monocular {
                            self.need_new_keyframe_mono(&st, &frame, n)?
                        } else {
                            self.need_new_keyframe(&st, &frame, n)?
                        };
                        if need {
                            let kf = self.create_keyframe(&mut st, &mut frame)?;
                            // Monocular: the next frame tracks against this keyframe's points.
                            self.keyframe_deferred = self.config.monocular;
                            keyframes.push(NewKeyFrame {
                                kf,
                                seq: st.n_keyframes_created,
                                frame: index,
                            });
                        }
                        // Outliers do not carry over to the next frame.
                        for (m, o) in frame.map_points.iter_mut().zip(&frame.outliers) {
                            if *o {
                                *m = None;
                            }
                        }
                    }
                    None => {
                        self.start_outage(index)?;
                        // The velocity is kept: the next frame predicts over the gap.
                        self.state = TrackState::Lost;
                    }
                }
            }
            // With loop closing in its own thread the map may move before the trajectory entry
            // is written: take the frame's pose relative to its reference keyframe as tracked.
            if self.loop_thread.is_some() {
                if let (TrackState::Ok, Some(T), Some(r)) =
                    (self.state, frame.T_c_w, self.reference_kf)
                {
                    tracked_ref = Some((r, T.compose(&st.keyframe_T_w_c(r)?)));
                }
            }
        }
        for &new in &keyframes {
            self.hand_to_local_mapping(new, &mut timing)?;
            if let Some(b) = self.back_end.as_mut() {
                b.push_keyframe(new.kf);
            }
        }
        self.run_back_end(&mut frame)?;
        // Trajectory entry (after inline local mapping, so relative to the adjusted keyframe).
        let T_c_w = match (self.state, frame.T_c_w) {
            (TrackState::Ok, Some(T)) => Some(T),
            _ => None,
        };
        let st = shared.lock_as(LockRole::Tracking)?;
        let entry = match (T_c_w, self.reference_kf) {
            (Some(T), Some(r)) => {
                let T_c_ref = match tracked_ref {
                    Some((r0, T_c_ref)) if r0 == r => T_c_ref,
                    _ => T.compose(&st.keyframe_T_w_c(r)?),
                };
                TrajectoryEntry {
                    timestamp,
                    reference: Some(r),
                    T_c_ref,
                    state: TrackState::Ok,
                }
            }
            _ => self.repeated_entry(timestamp),
        };
        let T_w_c = pose_of(&st, &entry)?;
        drop(st);
        self.trajectory.push(entry);
        self.timings.push(timing);
        if self.state == TrackState::Ok {
            self.last_frame = Some(frame);
        }
        Ok(TrackResult {
            state: self.state,
            T_w_c,
            inliers,
            keyframe: keyframes.last().map(|k| k.kf),
            timing,
        })
    }

    /// The entry of a frame without a pose of its own: the last known pose, flagged.
    fn repeated_entry(&self, timestamp: f64) -> TrajectoryEntry {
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

    /// Records a frame that could not be processed (bad input): it takes a trajectory entry
    /// with the last known pose, and tracking is lost if it was running.
    /// A frame that could not be read at all (an unreadable image file): it takes a
    /// trajectory entry (the last known pose), counts as lost once tracking, and the next good
    /// frame relocalises.
    pub fn record_unreadable_frame(&mut self, timestamp: f64) -> Result<()> {
        self.record_unusable_frame(timestamp)
    }

    /// Tells the back end's recovery that an outage starts at frame `index`: the last tracked
    /// frame's pose and the velocity then, from which it predicts over the gap.
    fn start_outage(&mut self, index: usize) -> Result<()> {
        if let Some(mut b) = back_end_mut(&mut self.back_end, &self.loop_thread)? {
            let last = self.last_frame.as_ref();
            b.on_lost(
                last.and_then(|l| l.T_c_w),
                self.velocity,
                last.map_or(index, |l| l.index),
            );
        }
        Ok(())
    }

    fn record_unusable_frame(&mut self, timestamp: f64) -> Result<()> {
        let index = self.n_frames;
        self.n_frames += 1;
        if self.state == TrackState::Ok {
            // The outage starts here, as for a frame whose tracking failed (or the first
            // usable frame after a blank one would have no prediction to try).
            self.start_outage(index)?;
            self.state = TrackState::Lost;
        }
        let e = self.repeated_entry(timestamp);
        self.trajectory.push(e);
        self.timings.push(FrameTiming::default());
        Ok(())
    }

    fn initialize(&mut self, st: &mut MapState, frame: &mut Frame) -> Result<Option<KeyFrameId>> {
        let n_stereo = frame.features.stereo.iter().flatten().count();
        self.most_stereo_points = self.most_stereo_points.max(n_stereo);
        let needed = self
            .config
            .scaled_count(self.config.min_init_points, frame.len());
        self.init_points_needed = Some(needed);
        if n_stereo < needed {
            return Ok(None);
        }
        frame.T_c_w = Some(Se3::identity());
        let kf = st.map.add_keyframe(
            frame.index,
            frame.timestamp,
            Se3::identity(),
            frame.features.clone(),
        )?;
        for i in 0..frame.len() {
            if let Some(p_w) = frame.unproject_stereo(&self.config.rig, i) {
                let mp = st.map.add_map_point(p_w, kf, i)?;
                frame.map_points[i] = Some(mp);
            }
        }
        self.reference_kf = Some(kf);
        self.last_kf_frame = frame.index;
        st.n_keyframes_created = 1;
        Ok(Some(kf))
    }

    /// Steps 2: motion model, else reference keyframe. Returns whether the frame is tracked.
    fn track(&mut self, st: &MapState, frame: &mut Frame) -> Result<bool> {
        if let (Some(v), Some(last)) = (self.velocity, self.last_frame.as_ref()) {
            // Constant velocity over the frames since the last tracked one (a few at most).
            let gap = frame.index.saturating_sub(last.index);
            if let (Some(Tl), true) = (last.T_c_w, (1..=MAX_MOTION_GAP).contains(&gap)) {
                frame.T_c_w = Some(orthonormal(velocity_power(v, gap).compose(&Tl)));
                let rig = self.config.rig;
                let window = if self.config.monocular {
                    MOTION_WINDOW_MONO
                } else {
                    MOTION_WINDOW
                };
                let mut n =
                    search_by_projection_last(frame, last, &st.map, &rig, window, &self.thresholds);
                if n < MIN_MOTION_MATCHES {
                    frame.map_points.iter_mut().for_each(|m| *m = None);
                    n = search_by_projection_last(
                        frame,
                        last,
                        &st.map,
                        &rig,
                        2.0 * window,
                        &self.thresholds,
                    );
                }
                let inliers = if n >= MIN_MOTION_MATCHES {
                    self.optimize_frame(&st.map, frame, true)?
                } else {
                    0
                };
                tracing::debug!(frame = frame.index, matches = n, inliers, "motion model");
                if inliers >= MIN_POSE_INLIERS {
                    return Ok(true);
                }
            }
        }
        self.track_reference_keyframe(st, frame)
    }

    fn track_reference_keyframe(&mut self, st: &MapState, frame: &mut Frame) -> Result<bool> {
        let Some(r) = self.reference_kf else {
            return Ok(false);
        };
        frame.map_points.iter_mut().for_each(|m| *m = None);
        let kf = st.map.keyframe(r)?;
        let n = search_by_descriptor(frame, kf, &st.map, &self.thresholds);
        if n >= MIN_REFERENCE_MATCHES {
            frame.T_c_w = Some(
                self.last_frame
                    .as_ref()
                    .and_then(|l| l.T_c_w)
                    .unwrap_or(kf.T_c_w),
            );
            let matches = frame.map_points.clone();
            let inliers = self.optimize_frame(&st.map, frame, true)?;
            tracing::debug!(
                frame = frame.index,
                matches = n,
                inliers,
                "reference keyframe"
            );
            if inliers >= MIN_POSE_INLIERS {
                return Ok(true);
            }
            // An extension of ORB-SLAM2: the optimisation from the last pose did not converge
            // (mostly wrong matches, or a pose far from the last one): PnP on the same matches.
            frame.map_points = matches;
            if self.pose_by_pnp(st, frame, "reference keyframe, PnP")? {
                return Ok(true);
            }
        }
        // An extension of ORB-SLAM2: Lowe's ratio test left too few right matches (repeated
        // structure, descriptors weaker than ORB's, a fast turn): cross-checked nearest
        // neighbours of the reference keyframe's and the last frame's map points instead. They
        // keep more right matches and more wrong ones, so they go to PnP directly rather than
        // to the optimisation from the last pose.
        frame.map_points.iter_mut().for_each(|m| *m = None);
        let mut sources = vec![(&kf.features.descriptors, kf.map_points())];
        if let Some(last) = self.last_frame.as_ref().filter(|l| l.T_c_w.is_some()) {
            sources.push((&last.features.descriptors, &last.map_points[..]));
        }
        let mutual = search_by_mutual_nearest(frame, &sources, &st.map, self.thresholds.low);
        tracing::debug!(
            frame = frame.index,
            ratio_matches = n,
            mutual_matches = mutual,
            "reference keyframe: cross-checked matches"
        );
        if mutual < MIN_REFERENCE_MATCHES {
            frame.map_points.iter_mut().for_each(|m| *m = None);
            return Ok(false);
        }
        self.pose_by_pnp(st, frame, "reference keyframe, cross-checked, PnP")
    }

    /// EPnP inside RANSAC on the frame's current matches, then the pose-only optimisation
    /// ([`crate::relocalisation::pose_from_matches`], seeded by the frame index so that runs
    /// repeat). On success (≥ `MIN_POSE_INLIERS`) the frame keeps the pose and the inliers; on
    /// failure its pose is restored and its matches cleared.
    fn pose_by_pnp(&self, st: &MapState, frame: &mut Frame, stage: &'static str) -> Result<bool> {
        let before = frame.T_c_w;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(frame.index as u64);
        let rig = self.config.rig;
        let params = crate::relocalisation::tracking_pnp_params();
        let pnp =
            crate::relocalisation::pose_from_matches(frame, &st.map, &rig, &params, &mut rng)?;
        tracing::debug!(frame = frame.index, inliers = pnp, "{stage}");
        match pnp {
            Some(inliers) if inliers >= MIN_POSE_INLIERS => Ok(true),
            _ => {
                frame.T_c_w = before;
                frame.map_points.iter_mut().for_each(|m| *m = None);
                Ok(false)
            }
        }
    }

    /// Pose-only optimisation of `frame` against its matched points; with `discard` the
    /// outliers lose their match. Returns the inlier count.
    fn optimize_frame(&self, map: &Map, frame: &mut Frame, discard: bool) -> Result<usize> {
        Ok(crate::relocalisation::optimize_frame_pose_with(
            frame,
            map,
            &self.config.rig,
            discard,
        ))
    }

    /// Step 3; returns the inlier count on success.
    fn track_local_map(&mut self, st: &mut MapState, frame: &mut Frame) -> Result<Option<usize>> {
        let Some(T) = frame.T_c_w else {
            return Ok(None);
        };
        let map = &mut st.map;
        // Local keyframes: observers of the frame's points, weighted by shared points.
        let mut counts: BTreeMap<KeyFrameId, usize> = BTreeMap::new();
        for m in frame.map_points.iter().flatten() {
            if let Ok(mp) = map.map_point(*m) {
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
            let kf = map.keyframe(k)?;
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
            if let Ok(p) = map.map_point_mut(*m) {
                p.visible += 1;
            }
        }
        let mut seen: BTreeSet<MapPointId> = BTreeSet::new();
        let mut candidates: Vec<(MapPointId, Projection)> = Vec::new();
        for &k in &local {
            let Ok(kf) = map.keyframe(k) else {
                continue;
            };
            for m in kf.map_points().iter().flatten() {
                if matched.contains(m) || !seen.insert(*m) {
                    continue;
                }
                let Ok(mp) = map.map_point(*m) else {
                    continue;
                };
                if let Some(p) = project_in_frustum(map, mp, &T, &self.config.rig) {
                    candidates.push((*m, p));
                }
            }
        }
        for (m, _) in &candidates {
            if let Ok(p) = map.map_point_mut(*m) {
                p.visible += 1;
            }
        }
        search_local_points(frame, map, &candidates, LOCAL_MAP_WINDOW, &self.thresholds);
        let _ = self.optimize_frame(map, frame, false)?;
        let mut inliers = 0;
        for (m, &o) in frame.map_points.iter().zip(&frame.outliers) {
            if let (Some(m), false) = (m, o) {
                if let Ok(p) = map.map_point_mut(*m) {
                    p.found += 1;
                    if p.num_observations() > 0 {
                        inliers += 1;
                    }
                }
            }
        }
        tracing::debug!(
            frame = frame.index,
            candidates = candidates.len(),
            inliers,
            "local map"
        );
        Ok((inliers >= MIN_LOCAL_MAP_INLIERS).then_some(inliers))
    }

    fn need_new_keyframe(&self, st: &MapState, frame: &Frame, inliers: usize) -> Result<bool> {
        if self.localization_only {
            return Ok(false);
        }
        let n_kfs = st.map.num_keyframes();
        let min_obs = if n_kfs <= 2 { 2 } else { 3 };
        let n_ref = match self.reference_kf {
            Some(r) => st.map.keyframe(r)?.tracked_points(&st.map, min_obs),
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
        let n_kp = frame.len();
        let need_close = tracked_close < self.config.scaled_count(CLOSE_TRACKED_MAX, n_kp)
            && untracked_close > self.config.scaled_count(CLOSE_UNTRACKED_MIN, n_kp);
        let since = frame.index.saturating_sub(self.last_kf_frame);
        let max_frames = self.config.fps as usize;
        let inl = inliers as f64;
        let flags = &self.shared.flags;
        // Inline local mapping is always idle.
        let idle = self.mapper.is_none() || flags.accept_keyframes.load(Ordering::SeqCst);
        // ORB-SLAM2: mMinFrames = 0, so c1b is "local mapping idle".
        let c1a = since >= max_frames;
        let c1b = idle;
        let c1c = inl < WEAK_RATIO * n_ref as f64 || need_close;
        let c2 = (inl < REF_RATIO * n_ref as f64 || need_close) && inliers > MIN_KF_INLIERS;
        tracing::debug!(
            frame = frame.index,
            inliers,
            n_ref,
            tracked_close,
            untracked_close,
            need_close,
            idle,
            keyframe = (c1a || c1b || c1c) && c2,
            "keyframe decision"
        );
        if !((c1a || c1b || c1c) && c2) {
            return Ok(false);
        }
        if idle {
            return Ok(true);
        }
        // A busy mapper (ORB-SLAM2's real-time policy; with `wait_for_mapper` only when the
        // frame's wait for the mapper hit its guard): interrupt its BA; stereo keeps inserting
        // while the queue is short.
        flags.abort_ba.store(true, Ordering::SeqCst);
        Ok(flags.queued.load(Ordering::SeqCst) < MAX_QUEUED_KEYFRAMES)
    }

    fn create_keyframe(&mut self, st: &mut MapState, frame: &mut Frame) -> Result<KeyFrameId> {
        let T = frame
            .T_c_w
            .ok_or_else(|| SlamError::InvalidProblem("keyframe from an untracked frame".into()))?;
        let kf = st
            .map
            .add_keyframe(frame.index, frame.timestamp, T, frame.features.clone())?;
        st.n_keyframes_created += 1;
        let seq = st.n_keyframes_created;
        // Observations of the tracked points.
        for i in 0..frame.len() {
            if frame.outliers[i] {
                continue;
            }
            if let Some(m) = frame.map_points[i] {
                if st.map.contains_point(m) {
                    st.map.add_observation(kf, i, m)?;
                    st.map.update_normal_and_depth(m)?;
                    st.map.compute_descriptor(m)?;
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
        // Not scaled with the keypoints: with few of them every far point counts
        // (`SlamConfig`'s module doc).
        let min_new = MIN_NEW_CLOSE_POINTS;
        let mut n_points = 0;
        for (depth, i) in by_depth {
            let has_point = frame.map_points[i]
                .filter(|_| !frame.outliers[i])
                .is_some_and(|m| st.map.contains_point(m));
            if !has_point {
                if let Some(p_w) = frame.unproject_stereo(&self.config.rig, i) {
                    let m = st.map.add_map_point(p_w, kf, i)?;
                    frame.map_points[i] = Some(m);
                    frame.outliers[i] = false;
                    st.recent_points.push((m, seq));
                }
            }
            n_points += 1;
            if depth > th_depth && n_points > min_new {
                break;
            }
        }
        self.reference_kf = Some(kf);
        self.last_kf_frame = frame.index;
        Ok(kf)
    }
}

/// Whether a local-map result deserves a second opinion: none, or fewer than `ratio`
/// ([`WEAK_TRACK_RATIO`], monocular `WEAK_TRACK_RATIO_MONO`) of the last frame's tracked points.
fn is_weak(local: Option<usize>, last: Option<&Frame>, ratio: f64) -> bool {
    let last_tracked = last.map_or(0, |l| l.map_points.iter().flatten().count());
    local.is_none_or(|n| (n as f64) < ratio * last_tracked as f64)
}

/// `V^k` for a per-frame velocity `V` (`k` ≥ 1 compositions).
fn velocity_power(V: Se3, k: usize) -> Se3 {
    (1..k).fold(V, |acc, _| V.compose(&acc))
}

/// The per-frame velocity `exp(log(Δ) / k)` of a motion `Δ` over `k` frames (`Δ` for k ≤ 1).
fn velocity_root(delta: Se3, k: usize) -> Se3 {
    if k <= 1 {
        return delta;
    }
    Se3::exp(&(delta.log() / k as f64))
}

/// Whether `frame` repeats the last tracked frame bit for bit (same keypoints and
/// descriptors, at least one keypoint).
fn is_repeat(frame: &Frame, last: Option<&Frame>) -> bool {
    last.is_some_and(|l| {
        !frame.features.keypoints.is_empty()
            && l.features.keypoints == frame.features.keypoints
            && l.features.descriptors == frame.features.descriptors
    })
}

/// Mutable access to the back end, wherever it lives.
enum BackEndMut<'a> {
    Inline(&'a mut BackEnd),
    Threaded(MutexGuard<'a, BackEnd>),
}

impl Deref for BackEndMut<'_> {
    type Target = BackEnd;
    fn deref(&self) -> &BackEnd {
        match self {
            Self::Inline(b) => b,
            Self::Threaded(g) => g,
        }
    }
}

impl DerefMut for BackEndMut<'_> {
    fn deref_mut(&mut self) -> &mut BackEnd {
        match self {
            Self::Inline(b) => b,
            Self::Threaded(g) => g,
        }
    }
}

/// The back end for the tracker (which holds the map lock: map before back end).
fn back_end_mut<'a>(
    inline: &'a mut Option<BackEnd>,
    thread: &'a Option<LoopClosingThread>,
) -> Result<Option<BackEndMut<'a>>> {
    if let Some(b) = inline.as_mut() {
        return Ok(Some(BackEndMut::Inline(b)));
    }
    match thread {
        Some(t) => Ok(Some(BackEndMut::Threaded(t.back_end()?))),
        None => Ok(None),
    }
}
