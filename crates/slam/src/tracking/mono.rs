//! The monocular mode of [`System`] (ORB-SLAM2 `Tracking` with `MONOCULAR`).
//!
//! - **Input**: [`System::track_mono`] (left image) or [`System::track_mono_features`]
//!   (precomputed features); every keypoint is a monocular observation `(u, v)` (no stereo
//!   match), residuals are χ²-tested against 5.991 (2 dof) in pose optimisation and BA.
//! - **Initialisation** ([`crate::initializer`]): two-view reconstruction between a reference
//!   frame and the current one; then ORB-SLAM2's `CreateInitialMapMonocular`: keyframe 0 = the
//!   reference at the origin, keyframe 1 = the current frame at `T_c2_c1`, one map point per
//!   triangulated match, a **global bundle adjustment** (keyframe 0 fixed,
//!   [`INIT_BA_ITERATIONS`] LM iterations), observations with χ² > 5.991 dropped, and the
//!   **scale normalised** so that the median depth of the points in keyframe 0 is 1:
//!   `t₁ ← t₁ / d_med`, `p ← p / d_med`. Fewer than [`MIN_INIT_TRACKED`] points after that (or
//!   a non-positive median) resets the initialiser (ORB-SLAM2's `Reset`). The reference
//!   frame's trajectory entry then takes keyframe 0's pose; frames between the reference and
//!   the initialising frame keep the "not initialised" entry (identity).
//! - **Tracking** as for stereo, with ORB-SLAM2's monocular motion-model window
//!   ([`super::MOTION_WINDOW_MONO`] = 15 px instead of 7).
//! - **Keyframe decision** (ORB-SLAM2 `NeedNewKeyFrame`, monocular): with `n_ref` the
//!   reference keyframe's points with ≥ 2 (≤ 2 keyframes) or ≥ 3 observations, insert when
//!   `(frames since last KF ≥ fps ∨ local mapping idle) ∧ inliers < 0.9 n_ref ∧ inliers > 15`;
//!   a busy mapper only gets its BA interrupted (no queueing in the monocular mode), and in the
//!   threaded mode the next frame waits for it ([`System::wait_for_deferred_keyframe`]).
//! - **Local mapping** ([`crate::local_mapping`] with `monocular`): new points by the epipolar
//!   search of [`crate::triangulation`] over the 20 best covisibles, keyframe culling over all
//!   points, and recent points erased when fewer than 3 keyframes see them 2 keyframes after
//!   their creation (ORB-SLAM2 `cnThObs` = 2 for monocular).
//!
//! - **Loop closing** with Sim(3) ([`crate::loop_closing`], `fix_scale = false`): the scale drift
//!   is corrected with the loop.
//!
//! **Partial**: ORB-SLAM2's reset when tracking is lost within the first 5 keyframes is not
//! done (the system stays lost until relocalised).

use super::MIN_KF_INLIERS;
use crate::frame::Frame;
use crate::initializer::{InitAttempt, InitRecord};
use crate::map::FrameFeatures;
use crate::optim::Measurement;
use crate::optim::{bundle_adjust, BaObservation, BaOptions, BaProblem, CHI2_MONO};
use crate::shared::{ms_since, MapState, NewKeyFrame};
use crate::system::{FrameTiming, System, TrackResult, TrackState, TrajectoryEntry};
use crate::{Result, SlamError};
use ssp_features::{Extractor, Features, GrayImage};
use ssp_geometry::se3::orthonormal;
use ssp_geometry::two_view::TwoViewResult;
use ssp_geometry::{Se3, Vec2};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// Inlier ratio to the reference keyframe below which a keyframe is needed (ORB-SLAM2
/// monocular `thRefRatio` = 0.9).
const REF_RATIO_MONO: f64 = 0.9;
/// Iterations of the initial global BA (ORB-SLAM2 `GlobalBundleAdjustemnt(mpMap, 20)`).
pub const INIT_BA_ITERATIONS: usize = 20;
/// Points keyframe 1 must track after the initial BA (ORB-SLAM2: `TrackedMapPoints(1) < 100`
/// resets).
pub const MIN_INIT_TRACKED: usize = 100;

/// Longest a monocular frame waits for a busy mapper after a deferred keyframe; beyond it the
/// frame is tracked without waiting (a guard: the mapper takes well under a second per
/// keyframe).
const MAX_KEYFRAME_WAIT: Duration = Duration::from_secs(10);

impl<E> System<E> {
    /// Back-pressure on the tracker in the threaded monocular mode (not in ORB-SLAM2). ORB-SLAM2
    /// inserts a monocular keyframe only while local mapping is idle, and its examples feed the
    /// frames at the camera's rate, so on a fast machine the mapper is idle when a keyframe is
    /// needed. `ssp run` feeds recorded frames as fast as they are tracked, and then the tracker
    /// outran the mapper: on the half-resolution `loop` at load 5 it tracked frames 3–16 with
    /// one keyframe, its inliers fell from 163 to 30, and it was lost for the remaining 283
    /// frames (docs/RESULTS.md, "Session 5"). Waiting only when a keyframe was needed but
    /// refused still lost it at frame 100: each frame then tracked before the mapper had
    /// triangulated the last keyframe's new points, and 1.8 m between frames needs them. So
    /// after a monocular keyframe (or a refused one) the next frame waits (at most
    /// [`MAX_KEYFRAME_WAIT`], without holding the map lock) until the mapper has processed it
    /// and accepts keyframes again. Its image is extracted before it waits, so extraction still
    /// runs beside mapping, and frames after a non-keyframe never wait.
    pub(super) fn wait_for_deferred_keyframe(&mut self) {
        if !std::mem::take(&mut self.keyframe_deferred) {
            return;
        }
        self.wait_for_idle_mapper();
    }

    /// Waits (at most [`MAX_KEYFRAME_WAIT`]; the caller holds no map lock) until the mapping
    /// thread accepts keyframes again; returns the milliseconds waited (0 without a thread).
    pub(super) fn wait_for_idle_mapper(&self) -> f64 {
        let Some(m) = &self.mapper else { return 0.0 };
        let start = Instant::now();
        while !self.shared.flags.accept_keyframes.load(Ordering::SeqCst) {
            let gone = m.handle.as_ref().is_none_or(|h| h.is_finished());
            if gone || start.elapsed() > MAX_KEYFRAME_WAIT {
                break;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        start.elapsed().as_secs_f64() * 1e3
    }
}

impl<E: Extractor> System<E> {
    /// Tracks one image of a monocular camera (the left camera of the configured rig). Needs
    /// [`crate::SlamConfig::monocular`]. An image of another size than the camera's is a
    /// [`SlamError::BadInput`] and still takes a trajectory entry.
    pub fn track_mono(&mut self, image: &GrayImage, timestamp: f64) -> Result<TrackResult> {
        self.check_mono_image(image, timestamp)?;
        let t0 = Instant::now();
        let features = self.extractor.extract(image).map_err(|e| e.to_string());
        let extraction_ms = ms_since(t0);
        self.finish_mono(features, extraction_ms, timestamp)
    }
}

impl<E> System<E> {
    /// [`System::track_mono`] for features extracted outside the system (a pipeline; see
    /// [`System::track_stereo_extracted`]).
    pub fn track_mono_extracted(
        &mut self,
        image: &GrayImage,
        features: std::result::Result<Features, String>,
        extraction_ms: f64,
        timestamp: f64,
    ) -> Result<TrackResult> {
        self.check_mono_image(image, timestamp)?;
        self.finish_mono(features, extraction_ms, timestamp)
    }

    fn check_mono_image(&mut self, image: &GrayImage, timestamp: f64) -> Result<()> {
        self.require_mono()?;
        let (w, h) = (
            self.config.rig.left.width as usize,
            self.config.rig.left.height as usize,
        );
        if image.width() != w || image.height() != h {
            let n = self.n_frames;
            self.record_unusable_frame(timestamp)?;
            return Err(SlamError::BadInput(format!(
                "frame {n} ({timestamp} s): image is {}x{}, the camera is {w}x{h}",
                image.width(),
                image.height()
            )));
        }
        self.check_not_blank(image, "image", timestamp)
    }

    fn finish_mono(
        &mut self,
        features: std::result::Result<Features, String>,
        extraction_ms: f64,
        timestamp: f64,
    ) -> Result<TrackResult> {
        let features = match features {
            Ok(f) => f,
            Err(e) => return Err(self.extraction_failed(&e, timestamp)?),
        };
        let r = self.track_mono_features(features, timestamp)?;
        Ok(self.with_extraction_ms(r, extraction_ms))
    }
}

impl<E> System<E> {
    /// Tracks a monocular frame from already extracted features (see [`System::track_mono`]).
    pub fn track_mono_features(
        &mut self,
        features: Features,
        timestamp: f64,
    ) -> Result<TrackResult> {
        self.require_mono()?;
        self.check_mapper()?;
        let features = self.semantic_filter(features);
        let index = self.n_frames;
        let n = features.keypoints.len();
        let ff = FrameFeatures {
            keypoints: features.keypoints,
            descriptors: features.descriptors,
            stereo: vec![None; n],
        };
        let frame = match Frame::new(index, timestamp, features.width, features.height, ff) {
            Ok(f) => f,
            Err(e) => {
                self.record_unusable_frame(timestamp)?;
                return Err(e);
            }
        };
        self.n_frames += 1;
        self.track_frame(frame, FrameTiming::default(), timestamp)
    }

    fn require_mono(&self) -> Result<()> {
        if self.config.monocular {
            return Ok(());
        }
        Err(SlamError::Config {
            field: "monocular",
            value: "false".into(),
            reason: "monocular tracking needs SlamConfig::monocular = true",
        })
    }

    /// One step of the monocular initialisation; the new keyframes (0 and 1) on success.
    pub(super) fn initialize_mono(
        &mut self,
        st: &mut MapState,
        frame: &mut Frame,
    ) -> Result<Vec<NewKeyFrame>> {
        let camera = self.config.rig.left;
        let attempt = self.initializer.step(&camera, frame, &self.thresholds)?;
        let mut record = InitRecord {
            frame: frame.index,
            keypoints: frame.len(),
            outcome: attempt.describe(),
        };
        tracing::debug!(
            "frame {}: monocular initialisation ({} keypoints): {}",
            frame.index,
            record.keypoints,
            record.outcome
        );
        let keyframes = match attempt {
            InitAttempt::Accepted { pairs, result } => {
                match self.create_initial_map_mono(st, frame, &pairs, &result)? {
                    Ok(kfs) => kfs,
                    Err(why) => {
                        tracing::debug!("monocular initialisation: {why}, reset");
                        record.outcome = format!("{}; the map was dropped: {why}", record.outcome);
                        Vec::new()
                    }
                }
            }
            _ => Vec::new(),
        };
        self.init_log.push(record);
        Ok(keyframes)
    }

    /// ORB-SLAM2 `CreateInitialMapMonocular` (see the module doc); `Ok(Err(why))` when the
    /// map is dropped (the initialiser is then reset).
    fn create_initial_map_mono(
        &mut self,
        st: &mut MapState,
        frame: &mut Frame,
        pairs: &[(usize, usize)],
        result: &TwoViewResult,
    ) -> Result<std::result::Result<Vec<NewKeyFrame>, String>> {
        let Some(reference) = self.initializer.reference.clone() else {
            return Ok(Err("no reference frame".into()));
        };
        let pyr = &st.map.pyramid;
        let px = |f: &Frame, i: usize| {
            let k = &f.features.keypoints[i];
            (
                Vec2::new(f64::from(k.x), f64::from(k.y)),
                pyr.inv_sigma2(u32::from(k.octave)),
            )
        };
        // Global BA of the two-view map (keyframe 0 fixed).
        let mut problem = BaProblem {
            rig: self.config.rig,
            poses: vec![Se3::identity(), result.T_c2_c1],
            pose_fixed: vec![true, false],
            points: Vec::new(),
            observations: Vec::new(),
        };
        let mut used: Vec<(usize, usize)> = Vec::new();
        for (&(i1, i2), p) in pairs.iter().zip(&result.points_c1) {
            let Some(p) = p else { continue };
            let j = problem.points.len();
            problem.points.push(*p);
            let (uv1, w1) = px(&reference, i1);
            let (uv2, w2) = px(frame, i2);
            problem
                .observations
                .push(BaObservation::new(0, j, Measurement::Mono(uv1), w1));
            problem
                .observations
                .push(BaObservation::new(1, j, Measurement::Mono(uv2), w2));
            used.push((i1, i2));
        }
        bundle_adjust(
            &mut problem,
            &BaOptions {
                max_iterations: INIT_BA_ITERATIONS,
                ..BaOptions::default()
            },
        )?;
        let good: Vec<bool> = (0..used.len())
            .map(|j| {
                (0..2).all(|v| {
                    problem
                        .chi2(2 * j + v)
                        .is_some_and(|c| c.is_finite() && c <= CHI2_MONO)
                })
            })
            .collect();
        let mut depths: Vec<f64> = problem
            .points
            .iter()
            .zip(&good)
            .filter(|(_, &g)| g)
            .map(|(p, _)| p.z)
            .collect();
        let n_good = depths.len();
        if n_good < MIN_INIT_TRACKED {
            self.initializer.reset();
            return Ok(Err(format!(
                "{n_good} points after its bundle adjustment ({MIN_INIT_TRACKED} needed)"
            )));
        }
        let mid = n_good / 2;
        depths.select_nth_unstable_by(mid, f64::total_cmp);
        let median = depths[mid];
        if !(median.is_finite() && median > 0.0) {
            self.initializer.reset();
            return Ok(Err(format!("median depth {median} is not positive")));
        }
        let inv = 1.0 / median;
        let T1 = orthonormal(Se3::new(
            problem.poses[1].rotation,
            problem.poses[1].translation * inv,
        ));
        let kf0 = st.map.add_keyframe(
            reference.index,
            reference.timestamp,
            Se3::identity(),
            reference.features.clone(),
        )?;
        let kf1 = st
            .map
            .add_keyframe(frame.index, frame.timestamp, T1, frame.features.clone())?;
        for (j, &(i1, i2)) in used.iter().enumerate() {
            if !good[j] {
                continue;
            }
            let m = st.map.add_map_point(problem.points[j] * inv, kf0, i1)?;
            st.map.add_observation(kf1, i2, m)?;
            st.map.compute_descriptor(m)?;
            st.map.update_normal_and_depth(m)?;
            frame.map_points[i2] = Some(m);
        }
        st.map.update_connections(kf0)?;
        st.map.update_connections(kf1)?;
        frame.T_c_w = Some(T1);
        frame.outliers.iter_mut().for_each(|o| *o = false);
        st.n_keyframes_created += 1;
        let seq0 = st.n_keyframes_created;
        st.n_keyframes_created += 1;
        let seq1 = st.n_keyframes_created;
        self.reference_kf = Some(kf1);
        self.last_kf_frame = frame.index;
        // The reference frame is keyframe 0: its entry (already written) gets that pose.
        if let Some(e) = self.trajectory.get_mut(reference.index) {
            if e.timestamp == reference.timestamp {
                *e = TrajectoryEntry {
                    timestamp: reference.timestamp,
                    reference: Some(kf0),
                    T_c_ref: Se3::identity(),
                    state: TrackState::Ok,
                };
            }
        }
        tracing::info!(
            "monocular map initialised from frames {} and {} ({:?}, parallax {:.2}°, {} points)",
            reference.index,
            frame.index,
            result.model,
            result.parallax_deg,
            n_good
        );
        self.initializer.reset();
        Ok(Ok(vec![
            NewKeyFrame {
                kf: kf0,
                seq: seq0,
                frame: reference.index,
            },
            NewKeyFrame {
                kf: kf1,
                seq: seq1,
                frame: frame.index,
            },
        ]))
    }

    /// ORB-SLAM2 `NeedNewKeyFrame` for a monocular camera (see the module doc).
    pub(super) fn need_new_keyframe_mono(
        &mut self,
        st: &MapState,
        frame: &Frame,
        inliers: usize,
    ) -> Result<bool> {
        if self.localization_only {
            return Ok(false);
        }
        let min_obs = if st.map.num_keyframes() <= 2 { 2 } else { 3 };
        let n_ref = match self.reference_kf {
            Some(r) => st.map.keyframe(r)?.tracked_points(&st.map, min_obs),
            None => 0,
        };
        let since = frame.index.saturating_sub(self.last_kf_frame);
        let flags = &self.shared.flags;
        let idle = self.mapper.is_none() || flags.accept_keyframes.load(Ordering::SeqCst);
        let c1a = since >= self.config.fps as usize;
        let c1b = idle;
        let c2 = (inliers as f64) < REF_RATIO_MONO * n_ref as f64 && inliers > MIN_KF_INLIERS;
        // Wanted, but the mapper is busy: the next frame waits for it.
        self.keyframe_deferred = c2 && !idle;
        if !((c1a || c1b) && c2) {
            return Ok(false);
        }
        if idle {
            return Ok(true);
        }
        flags.abort_ba.store(true, Ordering::SeqCst);
        Ok(false)
    }
}
