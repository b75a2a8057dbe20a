//! The SLAM system (ORB-SLAM2's `System`): it owns the threads, their lifecycle and the public
//! calls.
//!
//! [`System::new`] (or [`System::without_extractor`], [`System::from_map`]) builds the shared
//! map state ([`crate::shared::Shared`]) from a [`SlamConfig`] and, unless
//! [`SlamConfig::deterministic`], starts the local mapping thread; the per-frame work behind
//! [`System::track_stereo`] and [`System::track_mono`] is [`crate::tracking`]. This module holds
//! the result types of those calls, the trajectory (one entry per frame, relative to a
//! reference keyframe: `T_w_c = T_w_ref · T_c_ref⁻¹`), the map and back-end accessors, and
//! [`System::shutdown`].
//!
//! **Local mapping** ([`crate::local_mapping`]): covisibility update, culling of recent map points,
//! new points between the keyframe and its 10 best covisibles, fusion of duplicate points with its
//! neighbours ([`crate::fusion`]), local bundle adjustment, keyframe culling. By default it runs in
//! **its own thread** as in ORB-SLAM2: the tracker sends each new keyframe over a channel, the
//! keyframe decision reads the mapper's "accept keyframes" flag (`c1b` = frames since last KF ≥ 0 ∧
//! mapper idle; by default a keyframe needed while the mapper is busy waits for it,
//! [`SlamConfig::wait_for_mapper`]; with that off, ORB-SLAM2's real-time policy: it raises the
//! abort-BA flag and is queued only while fewer than 3 wait), and [`System::shutdown`] drains the
//! queue and joins the thread.
//! With [`SlamConfig::deterministic`] the same steps run inline after the keyframe is created,
//! which makes a run bitwise reproducible (all containers iterate in id order and the optimisers
//! reduce in a fixed order). A failed or panicked mapping thread is reported as
//! [`SlamError::LocalMapping`] by the next call, never as a panic.
//!
//! **Back end** ([`System::enable_back_end`], off by default): with a vocabulary, a lost frame is
//! first recovered by bag-of-words relocalisation ([`crate::relocalisation`]), then from the
//! motion-model prediction over the outage, then by the reference keyframe as before; new
//! keyframes go to loop closing ([`crate::loop_closing`]) once local mapping has finished them. By
//! default loop closing runs in **its own thread**
//! ([`crate::loop_closing::thread::LoopClosingThread`]), fed by the mapping thread; it stops local
//! mapping for a correction, runs the global BA in the background and merges it through the
//! spanning tree; tracking waits on the map lock meanwhile and then re-reads its last frame's pose
//! from its reference keyframe (each frame's trajectory entry is taken relative to its reference
//! keyframe as tracked). The tracker reaches the back end (relocalisation) through its lock (order:
//! map, then back end), [`System::shutdown`] drains and joins the thread and puts the back end
//! back, and a failure or panic of the thread is reported as [`SlamError::LoopClosing`] by the next
//! call. With [`SlamConfig::deterministic`] loop closing and the global BA run inline in the
//! tracker's thread right after inline local mapping, as before (bit-identical trajectories).
//! Monocular configurations close loops in Sim(3).
//!
//! **Monocular mode** ([`SlamConfig::monocular`], [`System::track_mono`]): two-view
//! initialisation and monocular observations only, see [`crate::tracking::mono`] and
//! [`crate::initializer`].
//!
//! **Partial**: the monocular (Sim(3)) loop closing is tested on a synthetic map
//! (`tests/loop_sim3.rs`) but not yet measured end to end on a rendered sequence; detection and
//! verification hold the map lock, so tracking waits for them (ORB-SLAM2 tracks meanwhile).

use crate::config::SlamConfig;
use crate::contention::LockRole;
use crate::descriptor::DescriptorKind;
use crate::frame::Frame;
use crate::initializer::INIT_SEED;
use crate::local_mapping::{process_keyframe, run_mapper, MappingParams};
use crate::loop_closing::thread::LoopClosingThread;
use crate::loop_closing::BackEnd;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::MatchThresholds;
use crate::shared::{MapState, MapperMessage, MappingTiming, NewKeyFrame, Shared};
use crate::{Result, SlamError};
use ssp_features::Extractor;
use ssp_geometry::se3::orthonormal;
use ssp_geometry::Se3;
use std::ops::Deref;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, MutexGuard};
use std::thread::JoinHandle;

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
    /// Local mapping without the bundle adjustment (for a keyframe; in the threaded mode it is
    /// filled in when the mapper has processed the keyframe).
    pub local_map_ms: f64,
    /// Local bundle adjustment (same remark).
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
pub(crate) struct TrajectoryEntry {
    pub(crate) timestamp: f64,
    pub(crate) reference: Option<KeyFrameId>,
    pub(crate) T_c_ref: Se3,
    pub(crate) state: TrackState,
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

/// The local mapping thread and its channels.
pub(crate) struct Mapper {
    pub(crate) inbox: Sender<MapperMessage>,
    pub(crate) timings: Receiver<(usize, MappingTiming)>,
    pub(crate) handle: Option<JoinHandle<Result<()>>>,
}

/// The SLAM system.
pub struct System<E> {
    pub(crate) config: SlamConfig,
    pub(crate) extractor: E,
    pub(crate) params: MappingParams,
    pub(crate) shared: Arc<Shared>,
    /// `None` in the deterministic (inline) mode.
    pub(crate) mapper: Option<Mapper>,
    /// The error that ended the mapping or the loop-closing thread, returned by every later
    /// call.
    pub(crate) mapper_error: Option<SlamError>,
    /// Loop closing in its own thread (threaded mode with a back end); it then owns the back
    /// end until [`System::shutdown`] puts it back in `back_end`.
    pub(crate) loop_thread: Option<LoopClosingThread>,
    /// [`crate::shared::MappingFlags::corrections`] when the last frame was tracked.
    pub(crate) seen_corrections: usize,
    pub(crate) thresholds: MatchThresholds,
    pub(crate) state: TrackState,
    pub(crate) last_frame: Option<Frame>,
    pub(crate) velocity: Option<Se3>,
    pub(crate) reference_kf: Option<KeyFrameId>,
    pub(crate) last_kf_frame: usize,
    /// The most stereo keypoints a frame had while the stereo map was not initialised (what a
    /// run that never initialises reports against `min_init_points`).
    pub(crate) most_stereo_points: usize,
    /// The stereo points the last uninitialised frame needed (`min_init_points` scaled, see
    /// [`SlamConfig::scaled_count`]); `None` before the first stereo frame.
    pub(crate) init_points_needed: Option<usize>,
    /// Stereo frames that waited for a busy mapper before tracking ([`SlamConfig::wait_for_mapper`]) and
    /// the milliseconds they waited in all.
    pub(crate) mapper_waits: (usize, f64),
    /// Keypoints removed by [`SlamConfig::semantic_filter`], and in how many frames.
    pub(crate) semantic_dropped: (usize, usize),
    /// Monocular: every initialisation step until the map was made ([`System::init_log`]).
    pub(crate) init_log: Vec<crate::initializer::InitRecord>,
    /// The most keyframes that waited in the mapper's queue at once (threaded mode).
    pub(crate) max_mapper_queue: usize,
    /// Monocular: the last frame made a keyframe, or needed one while the mapper was busy, so
    /// the next one waits for the mapper ([`System::wait_for_deferred_keyframe`]).
    pub(crate) keyframe_deferred: bool,
    pub(crate) n_frames: usize,
    pub(crate) trajectory: Vec<TrajectoryEntry>,
    pub(crate) timings: Vec<FrameTiming>,
    /// Place recognition, loop closing, relocalisation ([`System::enable_back_end`]).
    pub(crate) back_end: Option<crate::loop_closing::BackEnd>,
    /// No keyframe insertion (a loaded map in localisation mode, [`crate::map_restore`]).
    pub(crate) localization_only: bool,
    /// Monocular two-view initialiser (used while not initialised in the monocular mode).
    pub(crate) initializer: crate::initializer::Initializer,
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
        let params = MappingParams {
            rig: config.rig,
            thresholds,
            th_depth: config.th_depth(),
            monocular: config.monocular,
            local_ba: config.local_ba,
        };
        let shared = Arc::new(Shared::with_delays(
            Map::new(config.pyramid.clone()),
            config.inject_delays,
        ));
        let mut initializer = crate::initializer::Initializer::new(INIT_SEED);
        initializer.matching = config.init_matching;
        let mapper = if config.deterministic {
            None
        } else {
            Some(spawn_mapper(Arc::clone(&shared), params)?)
        };
        Ok(Self {
            config,
            extractor,
            params,
            shared,
            mapper,
            mapper_error: None,
            loop_thread: None,
            seen_corrections: 0,
            thresholds,
            state: TrackState::NotInitialized,
            last_frame: None,
            velocity: None,
            reference_kf: None,
            most_stereo_points: 0,
            init_points_needed: None,
            mapper_waits: (0, 0.0),
            semantic_dropped: (0, 0),
            init_log: Vec::new(),
            max_mapper_queue: 0,
            last_kf_frame: 0,
            keyframe_deferred: false,
            n_frames: 0,
            trajectory: Vec::new(),
            timings: Vec::new(),
            back_end: None,
            localization_only: false,
            initializer,
        })
    }
}

/// Starts the local mapping thread.
fn spawn_mapper(shared: Arc<Shared>, params: MappingParams) -> Result<Mapper> {
    let (inbox, rx) = mpsc::channel();
    let (timings_tx, timings) = mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("ssp-local-mapping".into())
        .spawn(move || run_mapper(shared, params, rx, timings_tx))
        .map_err(|e| SlamError::LocalMapping(format!("cannot start the thread: {e}")))?;
    Ok(Mapper {
        inbox,
        timings,
        handle: Some(handle),
    })
}

impl<E: Extractor> System<E> {
    /// The extractor.
    pub fn extractor(&self) -> &E {
        &self.extractor
    }
}

impl<E> System<E> {
    /// Runs local mapping on a new keyframe inline (deterministic mode) or sends it to the
    /// mapping thread.
    pub(crate) fn hand_to_local_mapping(
        &mut self,
        new: NewKeyFrame,
        timing: &mut FrameTiming,
    ) -> Result<()> {
        match &self.mapper {
            None => {
                let t = process_keyframe(&self.shared, &self.params, new)?;
                timing.local_map_ms = t.local_map_ms;
                timing.local_ba_ms = t.local_ba_ms;
                Ok(())
            }
            Some(m) => {
                // Busy from now on, so the next frame does not count the mapper idle before
                // the thread has even received this keyframe.
                self.shared
                    .flags
                    .accept_keyframes
                    .store(false, Ordering::SeqCst);
                let queued = self.shared.flags.queued.fetch_add(1, Ordering::SeqCst) + 1;
                self.max_mapper_queue = self.max_mapper_queue.max(queued);
                if m.inbox.send(MapperMessage::KeyFrame(new)).is_err() {
                    self.shared.flags.queued.fetch_sub(1, Ordering::SeqCst);
                    // The thread is gone: collect its error.
                    self.check_mapper()?;
                    return Err(self.mapper_gone());
                }
                Ok(())
            }
        }
    }

    fn mapper_gone(&mut self) -> SlamError {
        let e = SlamError::LocalMapping("the local mapping thread has stopped".into());
        self.mapper_error.get_or_insert(e).clone()
    }

    /// Collects the timings the mapper has sent, and returns its error if it has stopped.
    pub(crate) fn check_mapper(&mut self) -> Result<()> {
        if let Some(e) = &self.mapper_error {
            return Err(e.clone());
        }
        if let Some(Err(e)) = self.loop_thread.as_mut().map(LoopClosingThread::check) {
            self.mapper_error = Some(e.clone());
            return Err(e);
        }
        let Some(m) = &mut self.mapper else {
            return Ok(());
        };
        while let Ok((frame, t)) = m.timings.try_recv() {
            if let Some(slot) = self.timings.get_mut(frame) {
                slot.local_map_ms = t.local_map_ms;
                slot.local_ba_ms = t.local_ba_ms;
            }
        }
        if m.handle.as_ref().is_some_and(JoinHandle::is_finished) {
            let result = m.handle.take().map(JoinHandle::join);
            let e = match result {
                Some(Ok(Err(e))) => SlamError::LocalMapping(e.to_string()),
                Some(Err(_)) => SlamError::LocalMapping("the local mapping thread panicked".into()),
                Some(Ok(Ok(()))) | None => {
                    SlamError::LocalMapping("the local mapping thread has stopped".into())
                }
            };
            self.mapper_error = Some(e.clone());
            return Err(e);
        }
        Ok(())
    }

    /// Finishes the run: in the threaded mode, lets local mapping process every queued
    /// keyframe and joins its thread, then lets loop closing process the keyframes local
    /// mapping handed it, waits for the running global BA and its merge, and joins that thread
    /// (the back end is then inline again, see [`System::back_end`]). Returns a thread's error
    /// if it failed. Later calls to the trajectory accessors see the final map; tracking after
    /// `shutdown` runs inline.
    pub fn shutdown(&mut self) -> Result<()> {
        if let Some(e) = &self.mapper_error {
            return Err(e.clone());
        }
        self.shutdown_mapper()?;
        let Some(t) = self.loop_thread.take() else {
            return Ok(());
        };
        match t.finish(&self.shared) {
            Ok(b) => {
                self.back_end = Some(b);
                Ok(())
            }
            Err(e) => {
                self.mapper_error = Some(e.clone());
                Err(e)
            }
        }
    }

    fn shutdown_mapper(&mut self) -> Result<()> {
        let Some(mut m) = self.mapper.take() else {
            return Ok(());
        };
        // A send error means the thread is already gone; join tells why.
        let _ = m.inbox.send(MapperMessage::Stop);
        let result = m.handle.take().map(JoinHandle::join);
        while let Ok((frame, t)) = m.timings.try_recv() {
            if let Some(slot) = self.timings.get_mut(frame) {
                slot.local_map_ms = t.local_map_ms;
                slot.local_ba_ms = t.local_ba_ms;
            }
        }
        let e = match result {
            Some(Ok(Ok(()))) | None => return Ok(()),
            Some(Ok(Err(e))) => SlamError::LocalMapping(e.to_string()),
            Some(Err(_)) => SlamError::LocalMapping("the local mapping thread panicked".into()),
        };
        self.mapper_error = Some(e.clone());
        Err(e)
    }

    /// Runs `f` on the map, holding its lock (the threaded mapper waits meanwhile). This is
    /// the only access to the map: it is behind a lock shared with the local mapping thread.
    /// Do not call `with_map` again inside `f` (the lock is not re-entrant).
    pub fn with_map<R>(&self, f: impl FnOnce(&Map) -> R) -> R {
        f(&self.shared.lock_for_reading().map)
    }

    /// Current tracking state.
    pub fn state(&self) -> TrackState {
        self.state
    }

    /// The latest frame's left keypoints and, per keypoint, the map point it was matched to
    /// (inliers only), if that frame was tracked (for viewers: tracked keypoints, matches).
    pub fn last_frame_observations(
        &self,
    ) -> Option<(Vec<ssp_features::Keypoint>, Vec<Option<MapPointId>>)> {
        let f = self.last_frame.as_ref()?;
        (self.state == TrackState::Ok && f.index + 1 == self.n_frames)
            .then(|| (f.features.keypoints.clone(), f.map_points.clone()))
    }

    /// Whether local mapping runs inline (deterministic mode).
    pub fn is_deterministic(&self) -> bool {
        self.config.deterministic
    }

    /// The most stereo keypoints (left keypoints with a stereo match) a frame had while the
    /// stereo map waited to be initialised; 0 before any such frame and in monocular mode.
    pub fn most_stereo_points_before_init(&self) -> usize {
        self.most_stereo_points
    }

    /// The stereo points the stereo initialisation asked of the last frame it saw
    /// (`min_init_points`, scaled to the frame's keypoints for learned extractors); `None`
    /// before any stereo frame.
    pub fn init_points_needed(&self) -> Option<usize> {
        self.init_points_needed
    }

    /// The contended acquisitions of the map lock so far, per (waiter, holder)
    /// ([`crate::contention`]).
    pub fn lock_waits(&self) -> Vec<crate::contention::LockWait> {
        self.shared.lock_waits.report()
    }

    /// Keypoints the semantic filter removed ([`crate::semantic`]) and the frames that had
    /// at least one removed.
    pub fn semantic_dropped(&self) -> (usize, usize) {
        self.semantic_dropped
    }

    /// A frame's features without the movable classes' keypoints ([`crate::semantic`]).
    pub(crate) fn semantic_filter(
        &mut self,
        features: ssp_features::Features,
    ) -> ssp_features::Features {
        let (kept, dropped) = self.config.semantic_filter.apply(features);
        if dropped > 0 {
            self.semantic_dropped.0 += dropped;
            self.semantic_dropped.1 += 1;
        }
        kept
    }

    /// How many stereo frames waited for a busy local mapper before tracking
    /// ([`SlamConfig::wait_for_mapper`]) and for how many milliseconds in all.
    pub fn mapper_waits(&self) -> (usize, f64) {
        self.mapper_waits
    }

    /// The monocular initialiser's matching recipe (set from the descriptor kind or the
    /// config when the system is built).
    pub fn init_matching(&self) -> crate::initializer::InitMatching {
        self.initializer.matching
    }

    /// Monocular: each initialisation step (frame, keypoints, what it found) until the map
    /// was made, or over the whole run when it never was; empty in stereo.
    pub fn init_log(&self) -> &[crate::initializer::InitRecord] {
        &self.init_log
    }

    /// The most keyframes that waited at once in the local mapper's queue (threaded mode; the
    /// keyframe being processed does not count). With [`SlamConfig::wait_for_mapper`] it is at
    /// most 1; ORB-SLAM2's real-time policy lets 3 wait.
    pub fn max_mapper_queue(&self) -> usize {
        self.max_mapper_queue
    }

    /// Number of keyframes removed by keyframe culling.
    pub fn num_culled_keyframes(&self) -> usize {
        self.shared.lock_for_reading().culled.len()
    }

    /// Per-frame component timings (in the threaded mode, a keyframe's local-mapping times
    /// appear once the mapper has processed it; all of them after [`System::shutdown`]).
    pub fn timings(&self) -> &[FrameTiming] {
        &self.timings
    }

    /// One pose per input frame (camera → world of the left camera), with the latest keyframe
    /// poses applied.
    pub fn trajectory(&self) -> Result<Vec<TrajectoryPose>> {
        let st = self.shared.lock_for_reading();
        self.trajectory
            .iter()
            .map(|e| {
                Ok(TrajectoryPose {
                    timestamp: e.timestamp,
                    T_w_c: pose_of(&st, e)?,
                    state: e.state,
                })
            })
            .collect()
    }

    /// Keyframe poses (timestamp, camera → world) in id order.
    pub fn keyframe_trajectory(&self) -> Vec<(f64, Se3)> {
        self.with_map(|m| m.keyframes().map(|k| (k.timestamp, k.T_w_c())).collect())
    }
}

impl<E> Drop for System<E> {
    /// Stops the mapping thread (without waiting for an error report: use
    /// [`System::shutdown`] for that).
    fn drop(&mut self) {
        if let Some(mut m) = self.mapper.take() {
            let _ = m.inbox.send(MapperMessage::Stop);
            if let Some(h) = m.handle.take() {
                let _ = h.join();
            }
        }
    }
}

/// Pose of a trajectory entry from its reference keyframe (live or culled).
pub(crate) fn pose_of(st: &MapState, e: &TrajectoryEntry) -> Result<Se3> {
    match e.reference {
        Some(r) => Ok(st.keyframe_T_w_c(r)?.compose(&e.T_c_ref.inverse())),
        None => Ok(Se3::identity()),
    }
}

impl<E> System<E> {
    /// Turns on place recognition with `vocabulary` (relocalisation when tracking is lost) and,
    /// with `loop_closing`, loop detection and correction (see [`crate::loop_closing`]). The
    /// vocabulary must be for the extractor's descriptors.
    pub fn enable_back_end(
        &mut self,
        vocabulary: Arc<crate::bow::Vocabulary>,
        loop_closing: bool,
        seed: u64,
    ) -> Result<()> {
        let options = crate::loop_closing::LoopClosingOptions {
            seed,
            // Monocular maps drift in scale: Sim(3) loops (ORB-SLAM2 `mbFixScale` = !mono).
            fix_scale: !self.config.monocular,
            ..Default::default()
        };
        // A running loop closer is replaced (stopped, its global BA aborted).
        self.loop_thread = None;
        self.back_end = Some(crate::loop_closing::BackEnd::new(
            vocabulary,
            self.thresholds,
            options,
            loop_closing,
        ));
        // A loaded map's keyframes join the keyframe database (crate::map_restore).
        self.index_map_keyframes()?;
        if self.mapper.is_some() {
            // Threaded mode: loop closing in its own thread, fed by local mapping.
            if let Some(b) = self.back_end.take() {
                let t = LoopClosingThread::spawn(Arc::clone(&self.shared), b, self.config.rig)?;
                self.loop_thread = Some(t);
            }
        }
        Ok(())
    }

    /// The back end, if enabled: loops closed, relocalisations, global BAs. While the
    /// loop-closing thread runs (threaded mode, before [`System::shutdown`]) this locks it:
    /// drop the view before calling [`System::with_map`] or tracking (lock order: map first).
    pub fn back_end(&self) -> Option<BackEndView<'_>> {
        match (&self.back_end, &self.loop_thread) {
            (Some(b), _) => Some(BackEndView::Inline(b)),
            (None, Some(t)) => Some(BackEndView::Threaded(t.back_end_for_reading())),
            (None, None) => None,
        }
    }

    /// Loop closing inline, on the keyframes local mapping has finished: at once in the
    /// deterministic mode (or after [`System::shutdown`], when the mapping thread is idle). A
    /// corrected map moves the current frame's pose with its reference keyframe. In the
    /// threaded mode the back end lives in the loop-closing thread and this does nothing.
    pub(crate) fn run_back_end(&mut self, frame: &mut Frame) -> Result<()> {
        let Some(b) = self.back_end.as_mut() else {
            return Ok(());
        };
        let idle = self.mapper.is_none() || self.shared.flags.queued.load(Ordering::SeqCst) == 0;
        if !idle {
            return Ok(());
        }
        let mut st = self.shared.lock_as(LockRole::LoopDetection)?;
        let before = match (frame.T_c_w, self.reference_kf) {
            (Some(T), Some(r)) => st
                .keyframe_T_w_c(r)
                .ok()
                .map(|T_w_r| (r, T.compose(&T_w_r))),
            _ => None,
        };
        let events = b.run_pending(&mut st.map, &self.config.rig)?;
        if !events.is_empty() {
            if let Some((r, T_c_r)) = before {
                let T_w_r = st.keyframe_T_w_c(r)?;
                frame.T_c_w = Some(orthonormal(T_c_r.compose(&T_w_r.inverse())));
            }
        }
        Ok(())
    }
}

/// The back end, inline or inside the loop-closing thread ([`System::back_end`]).
pub enum BackEndView<'a> {
    /// Owned by the system (deterministic mode, or after [`System::shutdown`]).
    Inline(&'a BackEnd),
    /// Locked inside the loop-closing thread.
    Threaded(MutexGuard<'a, BackEnd>),
}

impl Deref for BackEndView<'_> {
    type Target = BackEnd;
    fn deref(&self) -> &BackEnd {
        match self {
            Self::Inline(b) => b,
            Self::Threaded(g) => g,
        }
    }
}
