//! Place recognition and loop closing (ORB-SLAM2's `KeyFrameDatabase` and `LoopClosing`).
//!
//! **Place recognition** ([`PlaceRecognition`]): every keyframe gets its TF-IDF bag of words
//! and direct index (depth [`DIRECT_INDEX_DEPTH`]) from the vocabulary. A query scores the
//! database entries sharing ≥ 80 % of the best shared-word count (L1 score, see
//! [`crate::bow`]); as ORB-SLAM2's `DetectLoopCandidates`, each candidate's score is
//! accumulated over its 10 best covisible keyframes that were also scored, the best keyframe of
//! each group represents it, and groups whose accumulated score is > 0.75 of the best are kept.
//!
//! **Loop detection** ([`LoopClosing::process_keyframe`], ORB-SLAM2 `DetectLoop`): no loop
//! within [`LoopClosingOptions::min_keyframes_between`] keyframes of the last one; the minimum
//! score `s_min` is the lowest score between the keyframe and its covisible keyframes; candidates
//! score ≥ `s_min` and are not connected to the keyframe. **Temporal consistency**: a candidate's
//! group (it and its connected keyframes) is consistent with a group of the previous keyframe if
//! they share a keyframe; a candidate whose chain of consistent groups reaches
//! [`LoopClosingOptions::consistency`] (3) keyframes is accepted for geometric verification.
//!
//! **Geometric verification** (`ComputeSim3`): map point matches through the direct index
//! (ratio 0.75, strict descriptor threshold), ≥ 20; Horn's closed form inside RANSAC
//! ([`ssp_geometry::horn::sim3_ransac`]; SE(3) for stereo, Sim(3) for monocular), ≥ 20 inliers;
//! a refinement that re-estimates the transform from all the matches found by projecting the
//! candidate's points with it (standing in for ORB-SLAM2's `SearchBySim3`); then ORB-SLAM2's
//! `OptimizeSim3`, a reprojection refinement ([`ssp_geometry::sim3_opt`] for the monocular
//! Sim(3), the pose of the current keyframe against the loop points for the stereo SE(3)) that
//! must keep ≥ 20 inliers; then the map points of the candidate and its covisibles are
//! projected with `S_cw = S_cm S_mw` (window 10 px × scale) and the loop is accepted with
//! ≥ [`LoopClosingOptions::min_loop_matches`] (40) matched points.
//!
//! **Correction** (`CorrectLoop`): the current keyframe's neighbourhood is moved by
//! `S_iw,corr = (T_iw T_wc) S_cw` and their map points with them, `p ← S_iw,corr⁻¹ T_iw p`;
//! loop fusion replaces the current-side duplicates of loop points (and fuses the loop points
//! projected into every neighbour, window 4); the new covisibility links *to the loop side*
//! (the matched keyframe and its covisibles) become loop connections of the essential graph
//! ([`crate::optim::pose_graph`]) — ORB-SLAM2 takes every new link, but a link that fusion
//! creates to a keyframe just outside the neighbourhood on the same side of the loop, measured
//! from one corrected and one uncorrected pose, pins the loop's jump at the neighbourhood's
//! border; finally a global bundle adjustment (all keyframes and points, the first keyframe
//! fixed, 10 robust LM iterations).
//!
//! **Threads** ([`LoopClosingThread`], the default mode of [`crate::System`], after ORB-SLAM2's
//! `LoopClosing::Run`): loop closing runs in its own thread, fed by the local mapping thread
//! with each keyframe it has finished ([`crate::local_mapping::Shared::loop_inbox`]). Detection
//! and verification run under the map lock (tracking and local mapping wait between their own
//! steps: our map has a single lock, where ORB-SLAM2 lets tracking run). A verified loop first
//! aborts and joins a running global BA (ORB-SLAM2 `mbStopGBA`), then stops local mapping
//! between two keyframes (`RequestStop` / `isStopped`:
//! [`crate::local_mapping::Shared::stop_local_mapping`], which also aborts its running local
//! BA), and is corrected under the map lock (tracking waits, then re-reads its last frame's pose
//! from its reference keyframe, ORB-SLAM2 `UpdateLastFrame`). The **global BA** then runs on a
//! snapshot of every keyframe and point ([`GlobalBaJob`]) in a thread of its own, without any
//! lock, and is merged with local mapping stopped ([`merge_global_ba`]: snapshot keyframes take
//! their optimised pose, keyframes created meanwhile are corrected through the spanning tree,
//! `T_c_w,corr = T_c_w · T_w_p · T_p_w,corr`; snapshot points take their optimised position,
//! other points move with their reference keyframe). Its result is reported in
//! [`BackEnd::global_ba_reports`]. [`crate::System::shutdown`] drains the queue, waits for the
//! running global BA and its merge, and joins the threads; errors and panics of either thread
//! become [`SlamError::LoopClosing`] on the tracker's next call. In the deterministic mode
//! ([`crate::SlamConfig::deterministic`]) everything runs inline after local mapping, global BA
//! included, in the same order as before the thread existed (bit-identical trajectories).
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

use crate::bow::matching::BOW_MATCH_RATIO;
use crate::bow::{search_by_bow, BowDatabase, BowVector, FeatureVector};
use crate::bow::{QueryOptions, Vocabulary};
use crate::descriptor::Descriptors;
use crate::frame::Grid;
use crate::local_mapping::{orthonormal, Shared};
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::{nearest_candidate, project_in_frustum, MatchThresholds};
use crate::optim::pose_graph::{
    optimize_essential_graph, se3_of, sim3_of, EssentialGraphInput, EssentialGraphReport,
};
use crate::optim::{
    bundle_adjust_abortable, optimize_pose, BaOptions, BaProblem, BaReport, Measurement,
    PoseObservation, PoseOptOptions,
};
use crate::{Result, SlamError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ssp_geometry::horn::{sim3_ransac, Sim3Problem, Sim3RansacParams};
use ssp_geometry::sim3_opt::{optimize_sim3, Sim3OptOptions};
use ssp_geometry::{Se3, Sim3, StereoRig, Vec2, Vec3};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

/// Depth of the direct index from the root (ORB-SLAM2: 4 levels up from the leaves of its
/// L = 6 tree, i.e. depth 2).
pub const DIRECT_INDEX_DEPTH: u32 = 2;
/// Covisible keyframes over which a candidate's score is accumulated (ORB-SLAM2: 10).
const ACCUMULATION_NEIGHBOURS: usize = 10;
/// Groups kept: accumulated score above this fraction of the best (ORB-SLAM2: 0.75).
const ACCUMULATED_RATIO: f64 = 0.75;
/// Search radius factor of the loop fusion (ORB-SLAM2 `SearchAndFuse`: 4).
const FUSE_WINDOW: f64 = 4.0;
/// Iterations of the guided refinement RANSAC.
const REFINE_ITERATIONS: usize = 50;

/// Bags of words of the keyframes and the inverted-index database.
#[derive(Debug, Clone)]
pub struct PlaceRecognition {
    vocabulary: Arc<Vocabulary>,
    database: BowDatabase,
    bows: BTreeMap<KeyFrameId, (BowVector, FeatureVector)>,
}

impl PlaceRecognition {
    /// Empty, around a vocabulary.
    pub fn new(vocabulary: Arc<Vocabulary>) -> Self {
        Self {
            vocabulary,
            database: BowDatabase::new(),
            bows: BTreeMap::new(),
        }
    }

    /// The vocabulary.
    pub fn vocabulary(&self) -> &Vocabulary {
        &self.vocabulary
    }

    /// Bag of words and direct index of a descriptor set.
    pub fn transform(&self, descriptors: &Descriptors) -> Result<(BowVector, FeatureVector)> {
        let rows = descriptors.rows();
        self.vocabulary.transform(&rows, DIRECT_INDEX_DEPTH)
    }

    /// Computes (once) the bag of words of keyframe `kf`.
    pub fn compute(&mut self, map: &Map, kf: KeyFrameId) -> Result<()> {
        if !self.bows.contains_key(&kf) {
            let bv = self.transform(&map.keyframe(kf)?.features.descriptors)?;
            self.bows.insert(kf, bv);
        }
        Ok(())
    }

    /// Adds keyframe `kf` to the database (computing its bag of words if needed).
    pub fn insert(&mut self, map: &Map, kf: KeyFrameId) -> Result<()> {
        self.compute(map, kf)?;
        if let Some((bow, _)) = self.bows.get(&kf) {
            self.database.add(u64::from(kf.0), bow.clone());
        }
        Ok(())
    }

    /// Bag of words and direct index of a keyframe, if computed.
    pub fn get(&self, kf: KeyFrameId) -> Option<&(BowVector, FeatureVector)> {
        self.bows.get(&kf)
    }

    /// Number of keyframes in the database.
    pub fn len(&self) -> usize {
        self.database.len()
    }

    /// Whether the database is empty.
    pub fn is_empty(&self) -> bool {
        self.database.is_empty()
    }

    /// Candidates for `bow` among the live keyframes not in `exclude`, scoring ≥ `min_score`,
    /// grouped by covisibility with accumulated scores (see the module doc); best first.
    pub fn candidates(
        &self,
        map: &Map,
        bow: &BowVector,
        exclude: &BTreeSet<KeyFrameId>,
        min_score: f64,
    ) -> Vec<KeyFrameId> {
        let skip = |id: u64| {
            let k = KeyFrameId(id as u32);
            exclude.contains(&k) || map.keyframe(k).is_err()
        };
        let results = self.database.query(bow, &QueryOptions::default(), &skip);
        let scored: BTreeMap<KeyFrameId, f64> = results
            .iter()
            .map(|r| (KeyFrameId(r.id as u32), r.score))
            .collect();
        let mut groups: Vec<(f64, KeyFrameId)> = Vec::new();
        for r in results.iter().filter(|r| r.score >= min_score) {
            let k = KeyFrameId(r.id as u32);
            let Ok(kf) = map.keyframe(k) else { continue };
            let mut acc = r.score;
            let mut best = (r.score, k);
            for n in kf.best_covisibles(ACCUMULATION_NEIGHBOURS) {
                if let Some(&s) = scored.get(&n) {
                    acc += s;
                    if s > best.0 {
                        best = (s, n);
                    }
                }
            }
            groups.push((acc, best.1));
        }
        let best_acc = groups.iter().map(|g| g.0).fold(0.0, f64::max);
        groups.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut out = Vec::new();
        for (acc, k) in groups {
            if acc > ACCUMULATED_RATIO * best_acc && !out.contains(&k) {
                out.push(k);
            }
        }
        out
    }
}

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
        if map.keyframe(kf).is_err() {
            return Ok(None); // culled by local mapping
        }
        self.places.compute(map, kf)?;
        let candidates = if self.enabled {
            self.detect(map, kf)?
        } else {
            Vec::new()
        };
        self.places.insert(map, kf)?;
        if candidates.is_empty() {
            return Ok(None);
        }
        self.verify(map, rig, kf, &candidates)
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

    /// `DetectLoop`: consistent candidates.
    fn detect(&mut self, map: &Map, kf: KeyFrameId) -> Result<Vec<KeyFrameId>> {
        if kf.0 < self.last_loop_kf + self.options.min_keyframes_between {
            return Ok(Vec::new());
        }
        let key = map.keyframe(kf)?;
        let Some((bow, _)) = self.places.get(kf) else {
            return Ok(Vec::new());
        };
        let mut min_score = 1.0_f64;
        for &(c, _) in key.covisibles() {
            if let Some((b, _)) = self.places.get(c) {
                min_score = min_score.min(bow.l1_score(b));
            }
        }
        let mut exclude: BTreeSet<KeyFrameId> = key.covisibles().iter().map(|&(c, _)| c).collect();
        exclude.insert(kf);
        let candidates = self.places.candidates(map, bow, &exclude, min_score);
        if candidates.is_empty() {
            self.consistent_groups.clear();
            return Ok(Vec::new());
        }
        let mut current: Vec<(BTreeSet<KeyFrameId>, usize)> = Vec::new();
        let mut used = vec![false; self.consistent_groups.len()];
        let mut enough = Vec::new();
        for c in candidates {
            let mut group: BTreeSet<KeyFrameId> = map
                .keyframe(c)?
                .covisibles()
                .iter()
                .map(|&(k, _)| k)
                .collect();
            group.insert(c);
            let mut consistent_for_some = false;
            let mut enough_consistent = false;
            for (g, (prev, n)) in self.consistent_groups.iter().enumerate() {
                if prev.intersection(&group).next().is_none() {
                    continue;
                }
                consistent_for_some = true;
                let count = n + 1;
                if !used[g] {
                    current.push((group.clone(), count));
                    used[g] = true;
                }
                if count >= self.options.consistency && !enough_consistent {
                    enough.push(c);
                    enough_consistent = true;
                }
            }
            if !consistent_for_some {
                current.push((group, 0));
            }
        }
        self.consistent_groups = current;
        Ok(enough)
    }

    /// `ComputeSim3`: the first candidate that passes geometric verification.
    fn verify(
        &mut self,
        map: &Map,
        rig: &StereoRig,
        kf: KeyFrameId,
        candidates: &[KeyFrameId],
    ) -> Result<Option<LoopMatch>> {
        let cur = map.keyframe(kf)?;
        let Some(fv_cur) = self.places.get(kf).map(|(_, f)| f.clone()) else {
            return Ok(None);
        };
        let rows_cur = cur.features.descriptors.rows();
        for &c in candidates {
            let cand = map.keyframe(c)?;
            let Some(fv_c) = self.places.get(c).map(|(_, f)| f.clone()) else {
                continue;
            };
            let rows_c = cand.features.descriptors.rows();
            let raw = search_by_bow(
                &fv_cur,
                &rows_cur,
                &fv_c,
                &rows_c,
                self.thresholds.low,
                BOW_MATCH_RATIO,
            )?;
            // Pairs (keypoint in current, current point, candidate point).
            let pairs: Vec<(usize, MapPointId, MapPointId)> = raw
                .iter()
                .filter_map(|m| {
                    let a = cur.map_points().get(m.a).copied().flatten()?;
                    let b = cand.map_points().get(m.b).copied().flatten()?;
                    (map.contains_point(a) && map.contains_point(b)).then_some((m.a, a, b))
                })
                .collect();
            if pairs.len() < self.options.min_bow_matches {
                continue;
            }
            let Some((S_c1_c2, inliers)) = self.ransac(map, rig, kf, c, &pairs, None)? else {
                continue;
            };
            let S_c2_w = sim3_of(&cand.T_c_w);
            let mut S_cw = S_c1_c2.compose(&S_c2_w);
            // Loop points: the candidate's and its covisibles' map points.
            let loop_points = self.loop_points(map, c)?;
            let mut matched = vec![None; cur.features.len()];
            let mut n_inliers = inliers.len();
            for &(i, _, b) in &inliers {
                matched[i] = Some(b);
            }
            self.search_by_projection(map, rig, kf, &S_cw, &loop_points, &mut matched)?;
            // Refinement: re-estimate from every matched pair with a current-side point.
            let refined: Vec<(usize, MapPointId, MapPointId)> = matched
                .iter()
                .enumerate()
                .filter_map(|(i, m)| {
                    let b = (*m)?;
                    let a = cur.map_points()[i]?;
                    map.contains_point(a).then_some((i, a, b))
                })
                .collect();
            if refined.len() >= self.options.min_sim3_inliers {
                if let Some((S, inl)) =
                    self.ransac(map, rig, kf, c, &refined, Some(REFINE_ITERATIONS))?
                {
                    if inl.len() >= n_inliers {
                        S_cw = S.compose(&S_c2_w);
                        n_inliers = inl.len();
                        matched = vec![None; cur.features.len()];
                        for &(i, _, b) in &inl {
                            matched[i] = Some(b);
                        }
                        self.search_by_projection(map, rig, kf, &S_cw, &loop_points, &mut matched)?;
                    }
                }
            }
            if !self.options.fix_scale {
                // Reprojection refinement of the similarity (ORB-SLAM2's `OptimizeSim3`):
                // Horn's closed form weighs far points, whose triangulated depth is the least
                // certain, as much as near ones, and so sets the scale correction poorly.
                // Matches it rejects lose their pairing; the current keyframe's unpaired
                // projection matches are searched again with the refined transform.
                match optimize_loop_sim3(map, rig, kf, c, &S_cw, &matched)? {
                    Some((S, inl)) => {
                        S_cw = S;
                        n_inliers = inl.len();
                        matched = vec![None; cur.features.len()];
                        for &(i, _, b) in &inl {
                            matched[i] = Some(b);
                        }
                        self.search_by_projection(map, rig, kf, &S_cw, &loop_points, &mut matched)?;
                    }
                    None => continue,
                }
            }
            if self.options.fix_scale {
                // Reprojection refinement (ORB-SLAM2's `OptimizeSim3`, here SE(3)): Horn's
                // closed form weighs every 3-D point alike, and a stereo point's depth error
                // grows with z², so it leaves metres of error on a street scene; the pose of
                // the current keyframe against the fixed loop points, with its keypoints'
                // stereo/mono measurements and ORB-SLAM2's χ² rounds, removes it.
                if let Some(T) = refine_loop_pose(map, rig, kf, &S_cw, &mut matched)? {
                    S_cw = sim3_of(&T);
                    self.search_by_projection(map, rig, kf, &S_cw, &loop_points, &mut matched)?;
                }
            }
            let n = matched.iter().flatten().count();
            tracing::debug!(
                "loop candidate {c:?} for {kf:?}: {} bow, {n_inliers} inliers, {n} matches",
                pairs.len()
            );
            if n >= self.options.min_loop_matches {
                return Ok(Some(LoopMatch {
                    loop_kf: c,
                    S_cw,
                    inliers: n_inliers,
                    matched,
                }));
            }
        }
        Ok(None)
    }

    /// Horn + RANSAC between keyframes 1 (`kf`) and 2 (`c`) on the point pairs; returns
    /// `S_c1_c2` and the inlier pairs.
    #[allow(clippy::type_complexity)]
    fn ransac(
        &mut self,
        map: &Map,
        rig: &StereoRig,
        kf: KeyFrameId,
        c: KeyFrameId,
        pairs: &[(usize, MapPointId, MapPointId)],
        max_iterations: Option<usize>,
    ) -> Result<Option<(Sim3, Vec<(usize, MapPointId, MapPointId)>)>> {
        let data = PairData::new(map, rig, kf, c, pairs)?;
        let mut params = Sim3RansacParams {
            min_inliers: self.options.min_sim3_inliers,
            fix_scale: self.options.fix_scale,
            ..Sim3RansacParams::default()
        };
        if let Some(m) = max_iterations {
            params.max_iterations = m;
        }
        let Ok(res) = sim3_ransac(&data.problem(rig), &params, &mut self.rng) else {
            return Ok(None);
        };
        if res.n_inliers < self.options.min_sim3_inliers {
            return Ok(None);
        }
        Ok(Some((res.S_c1_c2, data.select(&res.inliers))))
    }

    /// Map points of `c` and its covisible keyframes (id order, unique).
    fn loop_points(&self, map: &Map, c: KeyFrameId) -> Result<Vec<MapPointId>> {
        let mut kfs: Vec<KeyFrameId> = map
            .keyframe(c)?
            .covisibles()
            .iter()
            .map(|&(k, _)| k)
            .collect();
        kfs.push(c);
        let mut pts = BTreeSet::new();
        for k in kfs {
            if let Ok(kf) = map.keyframe(k) {
                pts.extend(
                    kf.map_points()
                        .iter()
                        .flatten()
                        .filter(|m| map.contains_point(**m)),
                );
            }
        }
        Ok(pts.into_iter().collect())
    }

    /// Projects `points` into keyframe `kf` with `S_cw` and matches the free keypoints
    /// (ORB-SLAM2's `SearchByProjection(KF, Scw, ...)`); returns the new matches.
    fn search_by_projection(
        &self,
        map: &Map,
        rig: &StereoRig,
        kf: KeyFrameId,
        S_cw: &Sim3,
        points: &[MapPointId],
        matched: &mut [Option<MapPointId>],
    ) -> Result<usize> {
        let key = map.keyframe(kf)?;
        let T = se3_of(S_cw);
        let grid = Grid::new(
            &key.features.keypoints,
            rig.left.width as usize,
            rig.left.height as usize,
        );
        let already: BTreeSet<MapPointId> = matched.iter().flatten().copied().collect();
        let mut n = 0;
        for &m in points {
            if already.contains(&m) {
                continue;
            }
            let Ok(mp) = map.map_point(m) else { continue };
            let Some(proj) = project_in_frustum(map, mp, &T, rig) else {
                continue;
            };
            let radius = self.options.projection_window * map.pyramid.scale(proj.level);
            let cands = key.features.keypoints.as_slice();
            let idx = grid.features_in_area(
                cands,
                proj.uv.x,
                proj.uv.y,
                radius,
                proj.level.saturating_sub(1),
                proj.level,
            );
            let best = nearest_candidate(
                &mp.descriptor.as_ref(),
                &key.features.descriptors,
                idx,
                |i| matched[i].is_some(),
            );
            if let Some((i, dist)) = best {
                if dist <= self.thresholds.low {
                    matched[i] = Some(m);
                    n += 1;
                }
            }
        }
        Ok(n)
    }

    /// `CorrectLoop`.
    fn correct(
        &mut self,
        map: &mut Map,
        rig: &StereoRig,
        kf: KeyFrameId,
        found: LoopMatch,
        inline_gba: bool,
    ) -> Result<LoopEvent> {
        map.update_connections(kf)?;
        let key = map.keyframe(kf)?;
        let T_wc = key.T_w_c();
        let centre_before = key.camera_center();
        let frames = (key.frame_index, map.keyframe(found.loop_kf)?.frame_index);
        let mut connected: Vec<KeyFrameId> = key.covisibles().iter().map(|&(k, _)| k).collect();
        connected.push(kf);
        connected.sort();
        // The loop side: the matched keyframe and its covisibles before any fusion (whose
        // points `loop_points` fuses into the neighbourhood).
        let loop_side: BTreeSet<KeyFrameId> = map
            .keyframe(found.loop_kf)?
            .covisibles()
            .iter()
            .map(|&(k, _)| k)
            .chain(std::iter::once(found.loop_kf))
            .filter(|k| !connected.contains(k))
            .collect();
        let mut previous: BTreeMap<KeyFrameId, BTreeSet<KeyFrameId>> = BTreeMap::new();
        let mut input = EssentialGraphInput {
            loop_kf: Some(found.loop_kf),
            fix_scale: self.options.fix_scale,
            ..EssentialGraphInput::default()
        };
        for &k in &connected {
            let kk = map.keyframe(k)?;
            previous.insert(k, kk.covisibles().iter().map(|&(c, _)| c).collect());
            let S_iw = sim3_of(&kk.T_c_w);
            let corr = if k == kf {
                found.S_cw
            } else {
                sim3_of(&kk.T_c_w.compose(&T_wc)).compose(&found.S_cw)
            };
            input.non_corrected.insert(k, S_iw);
            input.corrected.insert(k, corr);
        }
        // Move the neighbourhood's points and poses.
        for &k in &connected {
            let S_old = input.non_corrected[&k];
            let S_new_inv = input.corrected[&k].inverse();
            let pts: Vec<MapPointId> = map
                .keyframe(k)?
                .map_points()
                .iter()
                .flatten()
                .copied()
                .collect();
            for m in pts {
                if input.corrected_points.contains_key(&m) || !map.contains_point(m) {
                    continue;
                }
                let p = map.map_point_mut(m)?;
                p.p_w = S_new_inv.transform_point(&S_old.transform_point(&p.p_w));
                input.corrected_points.insert(m, k);
            }
            map.keyframe_mut(k)?.T_c_w = se3_of(&input.corrected[&k]);
        }
        for &m in input.corrected_points.keys() {
            if map.contains_point(m) {
                map.update_normal_and_depth(m)?;
            }
        }
        // Loop fusion: the current keyframe's matches.
        for (i, m) in found.matched.iter().enumerate() {
            let Some(m) = *m else { continue };
            if !map.contains_point(m) {
                continue;
            }
            match map.keyframe(kf)?.map_points()[i] {
                Some(cur) if cur == m => {}
                Some(cur) if map.contains_point(cur) => map.replace_map_point(cur, m)?,
                _ => {
                    if !map.map_point(m)?.observations().contains_key(&kf) {
                        map.add_observation(kf, i, m)?;
                        map.compute_descriptor(m)?;
                        map.update_normal_and_depth(m)?;
                    }
                }
            }
        }
        // Fuse the loop points into every neighbour.
        let loop_points = self.loop_points(map, found.loop_kf)?;
        for &k in &connected {
            if map.keyframe(k).is_ok() {
                self.fuse(map, rig, k, &loop_points)?;
            }
        }
        // New links.
        for &k in &connected {
            if map.keyframe(k).is_err() {
                continue;
            }
            map.update_connections(k)?;
            let now: BTreeSet<KeyFrameId> = map
                .keyframe(k)?
                .covisibles()
                .iter()
                .map(|&(c, _)| c)
                .collect();
            let prev = previous.get(&k).cloned().unwrap_or_default();
            // Only links to the loop side are loop connections. Fusion can also raise a
            // neighbour's weight with a keyframe just outside the neighbourhood (same side of
            // the loop) above the covisibility threshold; measured from the corrected pose of
            // one end and the uncorrected pose of the other, such an edge would encode the
            // loop's jump as a constraint and pin it at the neighbourhood's border (seen on
            // the 600-frame `loop` sequence: an essential graph stuck at 71 % of its initial
            // cost). ORB-SLAM2 keeps every new link; this is the one deviation.
            let new: BTreeSet<KeyFrameId> = now
                .into_iter()
                .filter(|c| !prev.contains(c) && !connected.contains(c) && loop_side.contains(c))
                .collect();
            if !new.is_empty() {
                input.loop_connections.insert(k, new);
            }
        }
        self.loop_edges.push((kf, found.loop_kf));
        input.loop_edges = self.loop_edges.clone();
        let essential = optimize_essential_graph(map, &input)?;
        if inline_gba && self.options.global_ba_iterations > 0 {
            global_bundle_adjustment(map, rig, self.options.global_ba_iterations)?;
        }
        self.last_loop_kf = kf.0;
        self.consistent_groups.clear();
        let centre_after = map.keyframe(kf)?.camera_center();
        tracing::info!(
            "loop closed: {kf:?} (frame {}) ↔ {:?} (frame {}), {} inliers, {} matches, moved {:.2} m",
            frames.0,
            found.loop_kf,
            frames.1,
            found.inliers,
            found.matched.iter().flatten().count(),
            (centre_after - centre_before).norm()
        );
        Ok(LoopEvent {
            current: kf,
            loop_kf: found.loop_kf,
            frames,
            inliers: found.inliers,
            matches: found.matched.iter().flatten().count(),
            S_cw: found.S_cw,
            correction_m: (centre_after - centre_before).norm(),
            essential,
        })
    }

    /// Projects `points` into keyframe `k` and fuses: a keypoint that already has a point gets
    /// it replaced by the loop point, a free keypoint gains an observation.
    fn fuse(
        &self,
        map: &mut Map,
        rig: &StereoRig,
        k: KeyFrameId,
        points: &[MapPointId],
    ) -> Result<usize> {
        let mut actions: Vec<(usize, MapPointId)> = Vec::new();
        {
            let key = map.keyframe(k)?;
            let grid = Grid::new(
                &key.features.keypoints,
                rig.left.width as usize,
                rig.left.height as usize,
            );
            let mut taken = BTreeSet::new();
            for &m in points {
                let Ok(mp) = map.map_point(m) else { continue };
                if mp.observations().contains_key(&k) {
                    continue;
                }
                let Some(proj) = project_in_frustum(map, mp, &key.T_c_w, rig) else {
                    continue;
                };
                let radius = FUSE_WINDOW * map.pyramid.scale(proj.level);
                let idx = grid.features_in_area(
                    &key.features.keypoints,
                    proj.uv.x,
                    proj.uv.y,
                    radius,
                    proj.level.saturating_sub(1),
                    proj.level,
                );
                let best = nearest_candidate(
                    &mp.descriptor.as_ref(),
                    &key.features.descriptors,
                    idx,
                    |i| taken.contains(&i),
                );
                if let Some((i, dist)) = best {
                    if dist <= self.thresholds.low {
                        taken.insert(i);
                        actions.push((i, m));
                    }
                }
            }
        }
        let mut n = 0;
        for (i, m) in actions {
            if !map.contains_point(m) || map.map_point(m)?.observations().contains_key(&k) {
                continue;
            }
            match map.keyframe(k)?.map_points()[i] {
                Some(cur) if cur == m => {}
                Some(cur) if map.contains_point(cur) => {
                    map.replace_map_point(cur, m)?;
                    n += 1;
                }
                _ => {
                    map.add_observation(k, i, m)?;
                    map.compute_descriptor(m)?;
                    map.update_normal_and_depth(m)?;
                    n += 1;
                }
            }
        }
        Ok(n)
    }
}

/// Pose-only refinement of the current keyframe `kf` against the loop points `matched` to its
/// keypoints, from `S_cw`; outlier matches are dropped. `None` (nothing changed) when fewer
/// than [`MIN_REFINED_INLIERS`] inliers remain.
fn refine_loop_pose(
    map: &Map,
    rig: &StereoRig,
    kf: KeyFrameId,
    S_cw: &Sim3,
    matched: &mut [Option<MapPointId>],
) -> Result<Option<Se3>> {
    let key = map.keyframe(kf)?;
    let mut idx = Vec::new();
    let mut obs = Vec::new();
    for (i, m) in matched.iter().enumerate() {
        let Some(m) = *m else { continue };
        let (Ok(mp), Some(kp)) = (map.map_point(m), key.features.keypoints.get(i)) else {
            continue;
        };
        let uv = Vec2::new(f64::from(kp.x), f64::from(kp.y));
        let measurement = match key.features.stereo.get(i).copied().flatten() {
            Some(st) => Measurement::Stereo(Vec3::new(uv.x, uv.y, st.u_right)),
            None => Measurement::Mono(uv),
        };
        idx.push(i);
        obs.push(PoseObservation {
            p_w: mp.p_w,
            measurement,
            information: map.pyramid.inv_sigma2(u32::from(kp.octave)),
        });
    }
    let res = optimize_pose(rig, &se3_of(S_cw), &obs, &PoseOptOptions::default());
    if res.num_inliers < MIN_REFINED_INLIERS {
        return Ok(None);
    }
    for (&i, &inlier) in idx.iter().zip(&res.inliers) {
        if !inlier {
            matched[i] = None;
        }
    }
    Ok(Some(res.T_c_w))
}

/// Inliers a refined loop pose needs (ORB-SLAM2 `OptimizeSim3`: 20).
const MIN_REFINED_INLIERS: usize = 20;

/// The two keyframes' view of loop point pairs `(keypoint in 1, point of 1, point of 2)`: each
/// point in its keyframe's camera frame, the pixel at which each keyframe sees it (keyframe 2:
/// its keypoint if it observes the point, else the point's projection, as ORB-SLAM2's
/// `Sim3Solver` takes the loop side's points from the candidate's covisibles too) and the
/// keypoint variances. Pairs whose point projects behind keyframe 2 are left out.
struct PairData {
    kept: Vec<(usize, MapPointId, MapPointId)>,
    p1: Vec<Vec3>,
    p2: Vec<Vec3>,
    uv1: Vec<Vec2>,
    uv2: Vec<Vec2>,
    s1: Vec<f64>,
    s2: Vec<f64>,
}

impl PairData {
    fn new(
        map: &Map,
        rig: &StereoRig,
        kf: KeyFrameId,
        c: KeyFrameId,
        pairs: &[(usize, MapPointId, MapPointId)],
    ) -> Result<Self> {
        let k1 = map.keyframe(kf)?;
        let k2 = map.keyframe(c)?;
        let mut d = PairData {
            kept: Vec::with_capacity(pairs.len()),
            p1: vec![],
            p2: vec![],
            uv1: vec![],
            uv2: vec![],
            s1: vec![],
            s2: vec![],
        };
        for &(i, a, b) in pairs {
            let pa = k1.T_c_w.transform_point(&map.map_point(a)?.p_w);
            let pb_point = map.map_point(b)?;
            let pb = k2.T_c_w.transform_point(&pb_point.p_w);
            let kp1 = &k1.features.keypoints[i];
            let (q2, oct2) = match pb_point.observations().get(&c) {
                Some(&j) => {
                    let kp = &k2.features.keypoints[j];
                    (Vec2::new(f64::from(kp.x), f64::from(kp.y)), kp.octave)
                }
                None => match rig.left.project(&pb) {
                    Some(q) => (q, 0),
                    None => continue,
                },
            };
            d.p1.push(pa);
            d.p2.push(pb);
            d.uv1.push(Vec2::new(f64::from(kp1.x), f64::from(kp1.y)));
            d.uv2.push(q2);
            d.s1.push(1.0 / map.pyramid.inv_sigma2(u32::from(kp1.octave)));
            d.s2.push(1.0 / map.pyramid.inv_sigma2(u32::from(oct2)));
            d.kept.push((i, a, b));
        }
        Ok(d)
    }

    fn problem<'a>(&'a self, rig: &'a StereoRig) -> Sim3Problem<'a> {
        Sim3Problem {
            camera1: &rig.left,
            camera2: &rig.left,
            p_c1: &self.p1,
            p_c2: &self.p2,
            uv1: &self.uv1,
            uv2: &self.uv2,
            sigma2_1: &self.s1,
            sigma2_2: &self.s2,
        }
    }

    /// The pairs whose flag is set.
    fn select(&self, flags: &[bool]) -> Vec<(usize, MapPointId, MapPointId)> {
        self.kept
            .iter()
            .zip(flags)
            .filter(|(_, &f)| f)
            .map(|(p, _)| *p)
            .collect()
    }
}

/// ORB-SLAM2's `OptimizeSim3` for a monocular loop: refines `S_c1_c2` by the two-sided
/// reprojection errors of every matched pair with a current-side point
/// ([`ssp_geometry::sim3_opt`]). Returns the refined `S_cw` and the inlier pairs, or `None`
/// when fewer than [`MIN_REFINED_INLIERS`] remain (the candidate is rejected, as ORB-SLAM2).
#[allow(clippy::type_complexity)]
fn optimize_loop_sim3(
    map: &Map,
    rig: &StereoRig,
    kf: KeyFrameId,
    c: KeyFrameId,
    S_cw: &Sim3,
    matched: &[Option<MapPointId>],
) -> Result<Option<(Sim3, Vec<(usize, MapPointId, MapPointId)>)>> {
    let cur = map.keyframe(kf)?;
    let pairs: Vec<(usize, MapPointId, MapPointId)> = matched
        .iter()
        .enumerate()
        .filter_map(|(i, m)| {
            let b = (*m)?;
            let a = cur.map_points().get(i).copied().flatten()?;
            (map.contains_point(a) && map.contains_point(b)).then_some((i, a, b))
        })
        .collect();
    let data = PairData::new(map, rig, kf, c, &pairs)?;
    let S_c2_w = sim3_of(&map.keyframe(c)?.T_c_w);
    let S_c1_c2 = S_cw.compose(&S_c2_w.inverse());
    let res = optimize_sim3(&data.problem(rig), &S_c1_c2, &Sim3OptOptions::default())?;
    if res.n_inliers < MIN_REFINED_INLIERS {
        return Ok(None);
    }
    Ok(Some((
        res.S_c1_c2.compose(&S_c2_w),
        data.select(&res.inliers),
    )))
}

/// Global bundle adjustment: every live keyframe and map point, the first keyframe fixed,
/// `iterations` robust LM iterations (ORB-SLAM2 `GlobalBundleAdjustemnt`: 10), written back
/// at once (the deterministic order).
pub fn global_bundle_adjustment(map: &mut Map, rig: &StereoRig, iterations: usize) -> Result<()> {
    let Some(mut job) = GlobalBaJob::prepare(map, rig)? else {
        return Ok(());
    };
    job.solve(iterations, &AtomicBool::new(false))?;
    for (i, &k) in job.kf_ids.iter().enumerate() {
        map.keyframe_mut(k)?.T_c_w = job.pose(i, k)?;
    }
    for (j, &m) in job.point_ids.iter().enumerate() {
        map.map_point_mut(m)?.p_w = job.problem.points[j];
        map.update_normal_and_depth(m)?;
    }
    Ok(())
}

/// A global bundle adjustment copied out of the map (ORB-SLAM2 `RunGlobalBundleAdjustment`'s
/// snapshot): every live keyframe (the first one fixed) and every observed map point.
#[derive(Debug, Clone)]
pub struct GlobalBaJob {
    kf_ids: Vec<KeyFrameId>,
    point_ids: Vec<MapPointId>,
    problem: BaProblem,
}

impl GlobalBaJob {
    /// The snapshot of `map`; `None` with fewer than 2 keyframes or no observation.
    pub fn prepare(map: &Map, rig: &StereoRig) -> Result<Option<Self>> {
        let kf_ids: Vec<KeyFrameId> = map.keyframes().map(|k| k.id).collect();
        if kf_ids.len() < 2 {
            return Ok(None);
        }
        let index: BTreeMap<KeyFrameId, usize> =
            kf_ids.iter().enumerate().map(|(i, &k)| (k, i)).collect();
        let mut problem = BaProblem {
            rig: *rig,
            poses: Vec::with_capacity(kf_ids.len()),
            pose_fixed: (0..kf_ids.len()).map(|i| i == 0).collect(),
            points: Vec::new(),
            observations: Vec::new(),
        };
        for &k in &kf_ids {
            problem.poses.push(map.keyframe(k)?.T_c_w);
        }
        let mut point_ids = Vec::new();
        for mp in map.map_points() {
            let j = problem.points.len();
            let mut n = 0;
            for (&k, &i) in mp.observations() {
                let Some(&pi) = index.get(&k) else { continue };
                let Some(o) = map.ba_observation(k, i, pi, j)? else {
                    continue;
                };
                problem.observations.push(o);
                n += 1;
            }
            if n == 0 {
                continue;
            }
            problem.points.push(mp.p_w);
            point_ids.push(mp.id);
        }
        if problem.observations.is_empty() {
            return Ok(None);
        }
        Ok(Some(Self {
            kf_ids,
            point_ids,
            problem,
        }))
    }

    /// Keyframes and points of the snapshot.
    pub fn size(&self) -> (usize, usize) {
        (self.kf_ids.len(), self.point_ids.len())
    }

    /// Optimises the snapshot (`iterations` robust LM iterations), stopping before the next
    /// linearisation once `abort` is raised (ORB-SLAM2 `mbStopGBA`).
    pub fn solve(&mut self, iterations: usize, abort: &AtomicBool) -> Result<BaReport> {
        bundle_adjust_abortable(
            &mut self.problem,
            &BaOptions {
                max_iterations: iterations,
                ..BaOptions::default()
            },
            abort,
        )
    }

    /// The optimised pose `i` (keyframe `k`), re-orthonormalised; a non-finite one is an error.
    fn pose(&self, i: usize, k: KeyFrameId) -> Result<Se3> {
        let T: Se3 = self.problem.poses[i];
        if !T.translation.iter().all(|v| v.is_finite()) {
            return Err(SlamError::InvalidProblem(format!(
                "global BA: keyframe {k:?} pose is not finite"
            )));
        }
        Ok(Se3::new(
            ssp_geometry::so3::orthonormalize(&T.rotation),
            T.translation,
        ))
    }

    /// The optimised poses and points, to merge with [`merge_global_ba`].
    pub fn result(&self) -> Result<GlobalBaResult> {
        let mut out = GlobalBaResult::default();
        for (i, &k) in self.kf_ids.iter().enumerate() {
            out.T_c_w.insert(k, self.pose(i, k)?);
        }
        for (j, &m) in self.point_ids.iter().enumerate() {
            out.p_w.insert(m, self.problem.points[j]);
        }
        Ok(out)
    }
}

/// Optimised poses and points of a background global BA.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GlobalBaResult {
    /// World → camera pose of each keyframe of the snapshot.
    pub T_c_w: BTreeMap<KeyFrameId, Se3>,
    /// Position of each map point of the snapshot.
    pub p_w: BTreeMap<MapPointId, Vec3>,
}

/// What [`merge_global_ba`] changed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GlobalBaMerge {
    /// Live keyframes that took their optimised pose.
    pub optimised_keyframes: usize,
    /// Keyframes created during the BA, corrected through the spanning tree.
    pub propagated_keyframes: usize,
    /// Live points that took their optimised position.
    pub optimised_points: usize,
    /// Points created during the BA, moved with their reference keyframe.
    pub moved_points: usize,
}

/// Merges a background global BA into a map that kept changing meanwhile (ORB-SLAM2
/// `RunGlobalBundleAdjustment`, after the optimisation), from the roots of the spanning tree
/// down: a keyframe of the snapshot takes its optimised pose `T_c_w,gba`; a keyframe `c`
/// created meanwhile is corrected as its parent `p` was, keeping the relative pose it has now,
/// `T_c_w,corr = (T_c_w · T_w_p) · T_p_w,corr` (ORB-SLAM2's `mTcwBefGBA` bookkeeping); then a
/// point of the snapshot takes its optimised position, and any other point follows its
/// reference keyframe `r` (its first live observer if `r` is gone):
/// `p_w ← T_r_w,corr⁻¹ · T_r_w,before · p_w`. Keyframes and points erased meanwhile are skipped;
/// a keyframe outside the tree (no path from a root) keeps its pose.
pub fn merge_global_ba(map: &mut Map, result: &GlobalBaResult) -> Result<GlobalBaMerge> {
    let mut report = GlobalBaMerge::default();
    let mut corrected: BTreeMap<KeyFrameId, Se3> = BTreeMap::new();
    let mut queue: VecDeque<KeyFrameId> = VecDeque::new();
    for kf in map.keyframes().filter(|k| k.parent().is_none()) {
        let T = result.T_c_w.get(&kf.id).copied().unwrap_or(kf.T_c_w);
        corrected.insert(kf.id, T);
        queue.push_back(kf.id);
    }
    while let Some(k) = queue.pop_front() {
        let key = map.keyframe(k)?;
        let T_w_k = key.T_w_c();
        let T_k_w_corr = corrected[&k];
        for &c in key.children() {
            let Ok(child) = map.keyframe(c) else { continue };
            if corrected.contains_key(&c) {
                continue; // a broken tree with a cycle: visit once
            }
            let T = match result.T_c_w.get(&c) {
                Some(T) => *T,
                None => {
                    report.propagated_keyframes += 1;
                    orthonormal(child.T_c_w.compose(&T_w_k).compose(&T_k_w_corr))
                }
            };
            corrected.insert(c, T);
            queue.push_back(c);
        }
    }
    let mut before: BTreeMap<KeyFrameId, Se3> = BTreeMap::new();
    for (&k, &T) in &corrected {
        let key = map.keyframe_mut(k)?;
        before.insert(k, key.T_c_w);
        key.T_c_w = T;
    }
    report.optimised_keyframes = corrected.len() - report.propagated_keyframes;
    let ids: Vec<MapPointId> = map.map_points().map(|p| p.id).collect();
    for m in ids {
        let mp = map.map_point(m)?;
        let p_w = match result.p_w.get(&m) {
            Some(p) => {
                report.optimised_points += 1;
                *p
            }
            None => {
                let reference = if map.keyframe(mp.ref_kf).is_ok() {
                    Some(mp.ref_kf)
                } else {
                    mp.observations().keys().next().copied()
                };
                let Some((T_before, T_corr)) =
                    reference.and_then(|r| Some((before.get(&r)?, corrected.get(&r)?)))
                else {
                    continue;
                };
                report.moved_points += 1;
                T_corr
                    .inverse()
                    .transform_point(&T_before.transform_point(&mp.p_w))
            }
        };
        map.map_point_mut(m)?.p_w = p_w;
        map.update_normal_and_depth(m)?;
    }
    Ok(report)
}

/// Where tracking stood when it was lost: the last tracked pose, the velocity then, and the
/// frame index (for [`crate::relocalisation::track_from_prediction`]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct LostState {
    T_c_w_last: Se3,
    velocity: Se3,
    last_index: usize,
}

/// Longest outage (frames) bridged by the motion-model prediction.
pub const MAX_PREDICTION_GAP: usize = 30;

/// The back end the [`crate::System`] drives: place recognition, loop closing and recovery of
/// lost tracking. Loop closing runs in the tracker's thread, on keyframes local mapping has
/// finished: at once in the deterministic mode, when the mapping thread is idle otherwise.
#[derive(Debug, Clone)]
pub struct BackEnd {
    /// Loop detection and correction (its database serves relocalisation too).
    pub closer: LoopClosing,
    pending: Vec<KeyFrameId>,
    rng: ChaCha8Rng,
    lost: Option<LostState>,
    relocalisations: Vec<(usize, KeyFrameId)>,
    recoveries: Vec<usize>,
    loop_ms: f64,
    global_ba: Vec<GlobalBaReport>,
}

/// One background global BA (threaded mode).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GlobalBaReport {
    /// The keyframe whose loop started it.
    pub loop_kf: u32,
    /// Keyframes and points of the snapshot.
    pub keyframes: usize,
    /// See `keyframes`.
    pub points: usize,
    /// Linearisations done.
    pub iterations: usize,
    /// Robust cost before and after.
    pub initial_cost: f64,
    /// See `initial_cost`.
    pub final_cost: f64,
    /// Stopped by a newer loop (or by dropping the system): nothing merged.
    pub aborted: bool,
    /// The merge, when not aborted.
    pub merge: GlobalBaMerge,
    /// Milliseconds from the snapshot to the end of the merge.
    pub ms: f64,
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
            rng: ChaCha8Rng::seed_from_u64(options.seed ^ 0x5eed),
            lost: None,
            relocalisations: Vec::new(),
            recoveries: Vec::new(),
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
    /// `last_index`) moving with `velocity` (kept from the first lost frame of an outage).
    pub fn on_lost(&mut self, T_c_w_last: Option<Se3>, velocity: Option<Se3>, last_index: usize) {
        if self.lost.is_none() {
            if let (Some(T), Some(v)) = (T_c_w_last, velocity) {
                self.lost = Some(LostState {
                    T_c_w_last: T,
                    velocity: v,
                    last_index,
                });
            }
        }
    }

    /// Tries to recover a lost frame: first from the motion-model prediction over the outage,
    /// then by bag-of-words relocalisation. On success the frame has its pose and matches.
    pub fn recover(
        &mut self,
        frame: &mut crate::frame::Frame,
        map: &Map,
        reference: Option<KeyFrameId>,
        rig: &StereoRig,
        thresholds: &MatchThresholds,
    ) -> Result<bool> {
        if let (Some(lost), Some(r)) = (self.lost, reference) {
            let gap = frame.index.saturating_sub(lost.last_index);
            if gap > 0 && gap <= MAX_PREDICTION_GAP && map.keyframe(r).is_ok() {
                let mut T = lost.T_c_w_last;
                for _ in 0..gap {
                    T = lost.velocity.compose(&T);
                }
                if crate::relocalisation::track_from_prediction(frame, map, r, &T, rig, thresholds)?
                    .is_some()
                {
                    self.recoveries.push(frame.index);
                    self.lost = None;
                    return Ok(true);
                }
            }
        }
        let r = crate::relocalisation::relocalise(
            frame,
            map,
            &self.closer.places,
            rig,
            thresholds,
            &crate::relocalisation::RelocOptions::default(),
            &mut self.rng,
        )?;
        if let Some(r) = r {
            self.relocalisations.push((frame.index, r.keyframe));
            self.lost = None;
            return Ok(true);
        }
        Ok(false)
    }

    /// Tracking is running again (by any means).
    pub fn on_tracked(&mut self) {
        self.lost = None;
    }

    /// Frames relocalised by bag of words, with the keyframe found.
    pub fn relocalisations(&self) -> &[(usize, KeyFrameId)] {
        &self.relocalisations
    }

    /// Frames recovered from the motion-model prediction after an outage.
    pub fn recoveries(&self) -> &[usize] {
        &self.recoveries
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

/// Messages to the loop-closing thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopMessage {
    /// A keyframe local mapping has finished.
    KeyFrame(KeyFrameId),
    /// Finish the queue, wait for the running global BA (and its merge), stop.
    Stop,
}

/// Loop closing in its own thread (ORB-SLAM2's `LoopClosing::Run`), fed by local mapping
/// through [`Shared::loop_inbox`]. Per keyframe it detects and verifies under the map lock
/// (tracking and local mapping wait between their own steps); on a loop it aborts a running
/// global BA and joins it, stops local mapping ([`Shared::stop_local_mapping`]), corrects the
/// loop under the map lock (tracking waits), and starts a global BA on a snapshot in a thread
/// of its own, which merges its result through the spanning tree ([`merge_global_ba`]) with
/// local mapping stopped. Lock order everywhere: mapping gate, map, back end.
pub struct LoopClosingThread {
    inbox: Sender<LoopMessage>,
    stop_gba: Arc<AtomicBool>,
    back_end: Arc<Mutex<BackEnd>>,
    handle: Option<JoinHandle<Result<()>>>,
}

impl LoopClosingThread {
    /// Starts the thread around `back_end` and attaches its inbox to `shared` (the mapping
    /// thread then hands it every keyframe it finishes).
    pub fn spawn(shared: Arc<Shared>, back_end: BackEnd, rig: StereoRig) -> Result<Self> {
        let (inbox, rx) = mpsc::channel();
        let stop_gba = Arc::new(AtomicBool::new(false));
        let back_end = Arc::new(Mutex::new(back_end));
        let (sh, be, stop) = (
            Arc::clone(&shared),
            Arc::clone(&back_end),
            Arc::clone(&stop_gba),
        );
        let handle = std::thread::Builder::new()
            .name("ssp-loop-closing".into())
            .spawn(move || run_loop_closing(&sh, &be, &rig, &rx, &stop))
            .map_err(|e| SlamError::LoopClosing(format!("cannot start the thread: {e}")))?;
        *shared
            .loop_inbox
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(inbox.clone());
        Ok(Self {
            inbox,
            stop_gba,
            back_end,
            handle: Some(handle),
        })
    }

    /// Queues a keyframe (normally local mapping does it); `false` if the thread is gone.
    pub fn send(&self, kf: KeyFrameId) -> bool {
        self.inbox.send(LoopMessage::KeyFrame(kf)).is_ok()
    }

    /// The back end, locked. Do not take the map lock while holding it (lock order: map
    /// first).
    pub fn back_end(&self) -> Result<MutexGuard<'_, BackEnd>> {
        lock_back_end(&self.back_end)
    }

    /// The back end, locked even if a panicking thread poisoned the lock (for reports).
    pub fn back_end_for_reading(&self) -> MutexGuard<'_, BackEnd> {
        self.back_end
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The thread's error if it has stopped (it only stops on an error or a panic before
    /// [`LoopClosingThread::finish`]).
    pub fn check(&mut self) -> Result<()> {
        if !self.handle.as_ref().is_some_and(JoinHandle::is_finished) {
            return Ok(());
        }
        Err(match self.handle.take().map(JoinHandle::join) {
            Some(Ok(Err(e))) => loop_error(e),
            Some(Err(_)) => SlamError::LoopClosing("the loop-closing thread panicked".into()),
            Some(Ok(Ok(()))) | None => {
                SlamError::LoopClosing("the loop-closing thread has stopped".into())
            }
        })
    }

    /// Processes every queued keyframe, waits for the running global BA and its merge, joins
    /// the thread and returns the back end (with its loops and reports).
    pub fn finish(mut self, shared: &Shared) -> Result<BackEnd> {
        *shared
            .loop_inbox
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = None;
        // A send error means the thread is gone; join tells why.
        let _ = self.inbox.send(LoopMessage::Stop);
        let result = self.handle.take().map(JoinHandle::join);
        match result {
            Some(Ok(Ok(()))) | None => {}
            Some(Ok(Err(e))) => return Err(loop_error(e)),
            Some(Err(_)) => {
                return Err(SlamError::LoopClosing(
                    "the loop-closing thread panicked".into(),
                ))
            }
        }
        let back_end = Arc::clone(&self.back_end);
        // The thread (and the global BA it joined) has ended: ours is the last other copy.
        drop(self);
        match Arc::try_unwrap(back_end) {
            Ok(m) => m
                .into_inner()
                .map_err(|_| SlamError::LoopClosing("the back end lock is poisoned".into())),
            Err(_) => Err(SlamError::LoopClosing(
                "the back end is still shared after the thread ended".into(),
            )),
        }
    }
}

impl Drop for LoopClosingThread {
    /// Stops the thread without waiting for the global BA (it is aborted, nothing merged).
    fn drop(&mut self) {
        self.stop_gba.store(true, Ordering::SeqCst);
        let _ = self.inbox.send(LoopMessage::Stop);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// A loop-closing error as [`SlamError::LoopClosing`] (kept as is if it already is one).
fn loop_error(e: SlamError) -> SlamError {
    match e {
        SlamError::LoopClosing(_) => e,
        other => SlamError::LoopClosing(other.to_string()),
    }
}

fn lock_back_end(b: &Mutex<BackEnd>) -> Result<MutexGuard<'_, BackEnd>> {
    b.lock().map_err(|_| {
        SlamError::LoopClosing("the back end lock is poisoned: a SLAM thread panicked".into())
    })
}

/// The body of the loop-closing thread, see [`LoopClosingThread`].
fn run_loop_closing(
    shared: &Arc<Shared>,
    back_end: &Arc<Mutex<BackEnd>>,
    rig: &StereoRig,
    inbox: &Receiver<LoopMessage>,
    stop_gba: &Arc<AtomicBool>,
) -> Result<()> {
    let mut gba: Option<JoinHandle<Result<()>>> = None;
    while let Ok(LoopMessage::KeyFrame(kf)) = inbox.recv() {
        let t = Instant::now();
        let found = {
            let st = shared.lock()?;
            let mut b = lock_back_end(back_end)?;
            b.closer.detect_and_verify(&st.map, rig, kf)?
        };
        if let Some(found) = found {
            // ORB-SLAM2 `CorrectLoop`: stop a running global BA, then local mapping.
            if let Some(h) = gba.take() {
                stop_gba.store(true, Ordering::SeqCst);
                join_gba(h)?;
            }
            stop_gba.store(false, Ordering::SeqCst);
            let _stopped = shared.stop_local_mapping();
            let mut st = shared.lock()?;
            let mut b = lock_back_end(back_end)?;
            // Local mapping may have culled either keyframe since the verification.
            if st.map.keyframe(kf).is_ok() && st.map.keyframe(found.loop_kf).is_ok() {
                b.closer.close(&mut st.map, rig, kf, found, false)?;
                shared.flags.corrections.fetch_add(1, Ordering::SeqCst);
                let iterations = b.closer.options.global_ba_iterations;
                if iterations > 0 {
                    if let Some(job) = GlobalBaJob::prepare(&st.map, rig)? {
                        let (sh, be, stop) = (
                            Arc::clone(shared),
                            Arc::clone(back_end),
                            Arc::clone(stop_gba),
                        );
                        let h = std::thread::Builder::new()
                            .name("ssp-global-ba".into())
                            .spawn(move || run_global_ba(&sh, &be, job, iterations, kf, &stop))
                            .map_err(|e| {
                                SlamError::LoopClosing(format!("cannot start the global BA: {e}"))
                            })?;
                        gba = Some(h);
                    }
                }
            }
        }
        lock_back_end(back_end)?.loop_ms += t.elapsed().as_secs_f64() * 1e3;
    }
    if let Some(h) = gba.take() {
        join_gba(h)?;
    }
    Ok(())
}

fn join_gba(h: JoinHandle<Result<()>>) -> Result<()> {
    match h.join() {
        Ok(r) => r,
        Err(_) => Err(SlamError::LoopClosing(
            "the global BA thread panicked".into(),
        )),
    }
}

/// The background global BA of the loop closed at `loop_kf`: optimise the snapshot without any
/// lock, then (unless aborted) merge it with local mapping stopped and the map locked.
fn run_global_ba(
    shared: &Shared,
    back_end: &Mutex<BackEnd>,
    mut job: GlobalBaJob,
    iterations: usize,
    loop_kf: KeyFrameId,
    stop: &AtomicBool,
) -> Result<()> {
    let t = Instant::now();
    let (keyframes, points) = job.size();
    let ba = job.solve(iterations, stop)?;
    let mut report = GlobalBaReport {
        loop_kf: loop_kf.0,
        keyframes,
        points,
        iterations: ba.iterations,
        initial_cost: ba.initial_cost,
        final_cost: ba.final_cost,
        aborted: true,
        merge: GlobalBaMerge::default(),
        ms: 0.0,
    };
    if !stop.load(Ordering::SeqCst) {
        let result = job.result()?;
        let _stopped = shared.stop_local_mapping();
        let mut st = shared.lock()?;
        if !stop.load(Ordering::SeqCst) {
            report.merge = merge_global_ba(&mut st.map, &result)?;
            report.aborted = false;
            shared.flags.corrections.fetch_add(1, Ordering::SeqCst);
        }
        report.ms = t.elapsed().as_secs_f64() * 1e3;
        lock_back_end(back_end)?.global_ba.push(report);
        return Ok(());
    }
    report.ms = t.elapsed().as_secs_f64() * 1e3;
    lock_back_end(back_end)?.global_ba.push(report);
    tracing::info!("global BA after the loop at {loop_kf:?}: aborted by a newer loop");
    Ok(())
}
