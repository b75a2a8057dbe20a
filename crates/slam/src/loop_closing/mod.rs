//! Loop closing (ORB-SLAM2's `LoopClosing`): detection, verification and correction of loops,
//! the global bundle adjustment after them, and the back end the [`crate::System`] drives.
//!
//! For each keyframe local mapping has finished, [`LoopClosing::process_keyframe`] asks the
//! keyframe database (`place_recognition`) for loop candidates and keeps the
//! temporally consistent ones, verifies them geometrically (`detect`: `DetectLoop`,
//! `ComputeSim3`), corrects the verified loop (`correct`: `CorrectLoop`, loop fusion, the
//! essential graph of [`crate::optim::pose_graph`]) and runs a global BA ([`global_ba`]). The
//! keyframe then joins the database. [`BackEnd`] bundles the loop closer with the recovery of
//! lost tracking (`recovery`); `thread::LoopClosingThread` runs it in its own thread
//! (the default mode), the deterministic mode runs it inline in the tracker's thread.
//!
//! **Sim(3)** (monocular maps, `fix_scale = false`, which [`crate::System::enable_back_end`]
//! sets for [`crate::SlamConfig::monocular`]): Horn's closed form with scale inside RANSAC, the
//! neighbourhood corrected by the similarity (poses `T = [R | t/s]` of `S_iw,corr`, points
//! `p ← S_iw,corr⁻¹ S_iw p`), a Sim(3) essential graph, then the global BA on monocular
//! observations. On the synthetic monocular ring with 0.5 % scale drift per keyframe
//! (`tests/loop_sim3.rs`) the loop's scale jump is estimated within 1.7 % and the second lap's
//! local scale goes from 0.72 to 0.97.
//!
//! On the rendered half-resolution `loop` (docs/RESULTS.md, "Session 5") monocular ORB and
//! sp-v1 close the loop and their Sim(3)-aligned ATE falls by ×0.18 and ×0.54.
//!
//! **Partial**: keyframes still
//! queued for local mapping during a correction are not corrected (as in ORB-SLAM2), and a
//! keyframe not yet in the spanning tree when a global BA merges keeps its pose.
//! On the rendered 600-frame `loop` sequence (ORB, docs/RESULTS.md) the essential graph
//! converges (cost 365 → 0.04 in 13 iterations) and the SE(3)-aligned ATE falls to 0.86 m.

mod correct;
mod detect;
pub mod global_ba;
pub(crate) mod thread;

pub use global_ba::{
    global_bundle_adjustment, merge_global_ba, GlobalBaJob, GlobalBaMerge, GlobalBaReport,
    GlobalBaResult,
};

use crate::bow::Vocabulary;
use crate::frame::Frame;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::MatchThresholds;
use crate::optim::pose_graph::EssentialGraphReport;
use crate::place_recognition::PlaceRecognition;
use crate::recovery::Recovery;
use crate::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ssp_geometry::{Se3, Sim3, StereoRig};
use std::collections::BTreeSet;
use std::sync::Arc;

/// Parameters of loop closing (defaults: ORB-SLAM2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopClosingOptions {
    /// No loop is searched for until this many keyframes after the last loop (10).
    pub min_keyframes_between: u32,
    /// Consistent keyframes needed (3).
    pub consistency: usize,
    /// Bag-of-words matches needed before RANSAC (20).
    pub min_bow_matches: usize,
    /// RANSAC inliers needed (20).
    pub min_sim3_inliers: usize,
    /// Matched points needed after the projection search (40).
    pub min_loop_matches: usize,
    /// Projection window of the loop-point search (10).
    pub projection_window: f64,
    /// Stereo: SE(3) instead of Sim(3).
    pub fix_scale: bool,
    /// Global BA iterations after the loop (10); 0 disables it.
    pub global_ba_iterations: usize,
    /// Seed of the RANSAC generator.
    pub seed: u64,
}

impl Default for LoopClosingOptions {
    fn default() -> Self {
        Self {
            min_keyframes_between: 10,
            consistency: 3,
            min_bow_matches: 20,
            min_sim3_inliers: 20,
            min_loop_matches: 40,
            projection_window: 10.0,
            fix_scale: true,
            global_ba_iterations: 10,
            seed: 0,
        }
    }
}

/// A closed loop.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopEvent {
    /// The keyframe that closed the loop.
    pub current: KeyFrameId,
    /// The keyframe it was matched with.
    pub loop_kf: KeyFrameId,
    /// Input frame indices of the two keyframes.
    pub frames: (usize, usize),
    /// RANSAC inliers.
    pub inliers: usize,
    /// Matched loop points after the projection search.
    pub matches: usize,
    /// The correction `S_cw` of the current keyframe.
    pub S_cw: Sim3,
    /// The camera centre moved by this much (metres).
    pub correction_m: f64,
    /// The essential-graph optimisation.
    pub essential: EssentialGraphReport,
}

/// A verified loop before correction.
struct LoopMatch {
    loop_kf: KeyFrameId,
    S_cw: Sim3,
    inliers: usize,
    /// Per keypoint of the current keyframe: the loop map point matched to it.
    matched: Vec<Option<MapPointId>>,
}

/// Loop detection, verification and correction.
#[derive(Debug, Clone)]
pub struct LoopClosing {
    /// Bags of words and the keyframe database (shared with relocalisation).
    pub places: PlaceRecognition,
    options: LoopClosingOptions,
    thresholds: MatchThresholds,
    rng: ChaCha8Rng,
    consistent_groups: Vec<(BTreeSet<KeyFrameId>, usize)>,
    last_loop_kf: u32,
    loop_edges: Vec<(KeyFrameId, KeyFrameId)>,
    events: Vec<LoopEvent>,
    enabled: bool,
}

impl LoopClosing {
    /// A loop closer; with `enabled = false` keyframes are only added to the database (for
    /// relocalisation).
    pub fn new(
        vocabulary: Arc<Vocabulary>,
        thresholds: MatchThresholds,
        options: LoopClosingOptions,
        enabled: bool,
    ) -> Self {
        Self {
            places: PlaceRecognition::new(vocabulary),
            rng: ChaCha8Rng::seed_from_u64(options.seed),
            options,
            thresholds,
            consistent_groups: Vec::new(),
            last_loop_kf: 0,
            loop_edges: Vec::new(),
            events: Vec::new(),
            enabled,
        }
    }

    /// The loops closed so far.
    pub fn events(&self) -> &[LoopEvent] {
        &self.events
    }

    /// Whether loop closing is on.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Runs detection (and, on success, verification and correction) for a new keyframe that
    /// local mapping has finished; the keyframe then joins the database.
    pub fn process_keyframe(
        &mut self,
        map: &mut Map,
        rig: &StereoRig,
        kf: KeyFrameId,
    ) -> Result<Option<LoopEvent>> {
        let Some(found) = self.detect_and_verify(map, rig, kf)? else {
            return Ok(None);
        };
        self.close(map, rig, kf, found, true).map(Some)
    }

    /// Detection and geometric verification of a new keyframe (which then joins the
    /// database); reads the map only.
    fn detect_and_verify(
        &mut self,
        map: &Map,
        rig: &StereoRig,
        kf: KeyFrameId,
    ) -> Result<Option<LoopMatch>> {
        let t = std::time::Instant::now();
        let candidates = self.detect_candidates(map, kf)?;
        let found = if candidates.is_empty() {
            None
        } else {
            self.verify(map, rig, kf, &candidates)?
        };
        tracing::debug!(
            keyframe = ?kf,
            candidates = candidates.len(),
            ms = t.elapsed().as_secs_f64() * 1e3,
            "loop detection and verification"
        );
        Ok(found)
    }

    /// The detection half of [`LoopClosing::detect_and_verify`]: the keyframe's bag of words
    /// (if not yet computed), its consistent candidates, and its entry in the database. The
    /// candidates are verified in order by [`LoopClosing::verify_candidate`]; verifying them one
    /// call each, in that order, finds what one call over all of them finds.
    fn detect_candidates(&mut self, map: &Map, kf: KeyFrameId) -> Result<Vec<KeyFrameId>> {
        if map.keyframe(kf).is_err() {
            return Ok(Vec::new()); // culled by local mapping
        }
        let t0 = std::time::Instant::now();
        self.places.compute(map, kf)?;
        let t1 = std::time::Instant::now();
        let candidates = if self.enabled {
            self.detect(map, kf)?
        } else {
            Vec::new()
        };
        self.places.insert(map, kf)?;
        tracing::debug!(
            keyframe = ?kf,
            candidates = candidates.len(),
            bow_ms = (t1 - t0).as_secs_f64() * 1e3,
            detect_ms = t1.elapsed().as_secs_f64() * 1e3,
            "loop detection"
        );
        Ok(candidates)
    }

    /// Geometric verification of one candidate of [`LoopClosing::detect_candidates`]; `None`
    /// when it fails or either keyframe has been culled since.
    fn verify_candidate(
        &mut self,
        map: &Map,
        rig: &StereoRig,
        kf: KeyFrameId,
        candidate: KeyFrameId,
    ) -> Result<Option<LoopMatch>> {
        if map.keyframe(kf).is_err() || map.keyframe(candidate).is_err() {
            return Ok(None);
        }
        self.verify(map, rig, kf, &[candidate])
    }

    /// Corrects a verified loop and records it; `inline_gba`: run the global BA at once (the
    /// deterministic order) instead of leaving it to the caller's background thread.
    fn close(
        &mut self,
        map: &mut Map,
        rig: &StereoRig,
        kf: KeyFrameId,
        found: LoopMatch,
        inline_gba: bool,
    ) -> Result<LoopEvent> {
        let event = self.correct(map, rig, kf, found, inline_gba)?;
        self.events.push(event.clone());
        Ok(event)
    }

    /// Global BA iterations after a loop (0: none).
    pub fn global_ba_iterations(&self) -> usize {
        self.options.global_ba_iterations
    }
}

/// The back end the [`crate::System`] drives: place recognition, loop closing and recovery of
/// lost tracking. Loop closing runs in the tracker's thread, on keyframes local mapping has
/// finished: at once in the deterministic mode, when the mapping thread is idle otherwise.
#[derive(Debug, Clone)]
pub struct BackEnd {
    /// Loop detection and correction (its database serves relocalisation too).
    pub closer: LoopClosing,
    pending: Vec<KeyFrameId>,
    /// Recovery of lost tracking: relocalisation, then the motion-model prediction.
    recovery: Recovery,
    loop_ms: f64,
    global_ba: Vec<GlobalBaReport>,
}

impl BackEnd {
    /// A back end around a vocabulary; `loop_closing = false` keeps place recognition for
    /// relocalisation only.
    pub fn new(
        vocabulary: Arc<Vocabulary>,
        thresholds: MatchThresholds,
        options: LoopClosingOptions,
        loop_closing: bool,
    ) -> Self {
        Self {
            closer: LoopClosing::new(vocabulary, thresholds, options, loop_closing),
            pending: Vec::new(),
            recovery: Recovery::new(options.seed),
            loop_ms: 0.0,
            global_ba: Vec::new(),
        }
    }

    /// Queues a new keyframe for place recognition / loop closing.
    pub fn push_keyframe(&mut self, kf: KeyFrameId) {
        self.pending.push(kf);
    }

    /// Runs loop closing on the queued keyframes; returns the loops closed.
    pub fn run_pending(&mut self, map: &mut Map, rig: &StereoRig) -> Result<Vec<LoopEvent>> {
        let t = std::time::Instant::now();
        let mut out = Vec::new();
        for kf in std::mem::take(&mut self.pending) {
            if let Some(e) = self.closer.process_keyframe(map, rig, kf)? {
                out.push(e);
            }
        }
        self.loop_ms += t.elapsed().as_secs_f64() * 1e3;
        Ok(out)
    }

    /// Records that tracking was lost after the frame tracked at `T_c_w_last` (index
    /// `last_index`) moving with `velocity` (`Recovery::on_lost`).
    pub fn on_lost(&mut self, T_c_w_last: Option<Se3>, velocity: Option<Se3>, last_index: usize) {
        self.recovery.on_lost(T_c_w_last, velocity, last_index);
    }

    /// Tries to recover a lost frame: first from the motion-model prediction over the outage,
    /// then by bag-of-words relocalisation against this back end's keyframe database
    /// (`Recovery::recover`). On success the frame has its pose and matches.
    pub fn recover(
        &mut self,
        frame: &mut Frame,
        map: &Map,
        reference: Option<KeyFrameId>,
        rig: &StereoRig,
        thresholds: &MatchThresholds,
    ) -> Result<bool> {
        self.recovery
            .recover(frame, map, &self.closer.places, reference, rig, thresholds)
    }

    /// Tracking is running again (by any means).
    pub fn on_tracked(&mut self) {
        self.recovery.on_tracked();
    }

    /// Frames relocalised by bag of words, with the keyframe found.
    pub fn relocalisations(&self) -> &[(usize, KeyFrameId)] {
        self.recovery.relocalisations()
    }

    /// Frames recovered from the motion-model prediction after an outage.
    pub fn recoveries(&self) -> &[usize] {
        self.recovery.recoveries()
    }

    /// Milliseconds spent in loop closing so far (detection, verification, correction; the
    /// background global BAs are in [`BackEnd::global_ba_reports`]).
    pub fn loop_closing_ms(&self) -> f64 {
        self.loop_ms
    }

    /// The background global BAs run so far (threaded mode; the deterministic mode runs them
    /// inline inside the loop correction).
    pub fn global_ba_reports(&self) -> &[GlobalBaReport] {
        &self.global_ba
    }
}
