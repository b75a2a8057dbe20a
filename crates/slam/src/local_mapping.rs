//! Local mapping, after ORB-SLAM2's `LocalMapping`, run either inline by the tracker
//! (`--deterministic`) or in its own thread fed by a channel of new keyframes.
//!
//! For each new keyframe `K` (processed in creation order):
//! 1. **insertion**: covisibility update of `K` (edge weight = shared points, ≥ 15 to connect,
//!    see [`crate::map`]);
//! 2. **recent map point culling**: a point created at keyframe `s` is erased when its found
//!    ratio `found / visible < 0.25`, or when `K`'s sequence number ≥ `s + 2` and fewer than 2
//!    (monocular: 3) keyframes observe it; it leaves the recent list at `s + 3` (ORB-SLAM2
//!    `MapPointCulling`);
//! 3. **new points** by triangulation between `K` and its 10 best covisibles (20 in the
//!    monocular mode; keypoints without depth by epipolar search, [`crate::triangulation`]);
//! 4. when no other keyframe waits: **fusion of duplicates** with the neighbours of `K`
//!    ([`crate::fusion`], both directions), then **local bundle adjustment** over `K` and its
//!    covisibles (all other observers fixed; 5 robust Huber iterations, outliers deactivated,
//!    10 more without the kernel; observations still above χ² (5.991 mono, 7.815 stereo) are
//!    removed) and **keyframe culling** (a covisible of `K` older than `K` is erased when more
//!    than 90 % of its close points — depth < 35 b; all its points in the monocular mode —
//!    are seen by ≥ 3 other keyframes at the same or a finer octave; its pose is kept relative
//!    to its spanning-tree parent, ORB-SLAM2's `mTcp`, so that trajectory entries referring to
//!    it stay valid).
//!
//! **Concurrency.** The map lives in a [`crate::shared::MapState`] behind a `Mutex`. The tracker
//! holds the lock while it tracks one frame; local mapping holds it for each step above, except the
//! bundle adjustment, which copies its problem under the lock ([`LocalBaJob::prepare`]), optimises
//! without it, and writes back under it ([`LocalBaJob::apply`]) only what still exists (a keyframe
//! culled or a point erased meanwhile is skipped). As in ORB-SLAM2, the tracker reads an "accept
//! keyframes" flag (false while a keyframe is being processed) in its keyframe decision and raises
//! an abort flag that stops the running bundle adjustment before its next linearisation when it
//! inserts a keyframe anyway. In the inline mode the same code runs with an uncontended lock, in a
//! fixed order, so a run is bitwise reproducible. The thread holds a gate
//! ([`crate::shared::Shared::stop_local_mapping`]) while it processes a keyframe: the loop-closing
//! thread takes it to keep local mapping stopped between two keyframes during a loop correction or
//! a global-BA merge (ORB-SLAM2 `RequestStop` / `isStopped`), and each finished keyframe is handed
//! to that thread ([`crate::shared::Shared::loop_inbox`]).
//!
//! A failure of the mapping thread ends it; the tracker returns its error on the next call
//! ([`crate::SlamError::LocalMapping`]); a panic inside it poisons the lock, which the tracker
//! also reports as an error instead of panicking.

use crate::contention::LockRole;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::MatchThresholds;
use crate::optim::{bundle_adjust_abortable, BaOptions, BaProblem, BaReport};
use crate::shared::{ms_since, MapState, MapperMessage, MappingTiming, NewKeyFrame, Shared};
use crate::Result;
use ssp_geometry::se3::orthonormal;
use ssp_geometry::StereoRig;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::Arc;
use std::time::Instant;

/// Recent map point culling (ORB-SLAM2 `MapPointCulling`): minimum found ratio.
const MIN_FOUND_RATIO: f64 = 0.25;
/// Keyframes after creation when a point must be seen by at least 2 keyframes.
const CULL_AFTER_KFS: u32 = 2;
/// Observers a monocular point needs `CULL_AFTER_KFS` keyframes after its creation (ORB-SLAM2
/// `MapPointCulling`: more than `cnThObs` = 2).
const MIN_OBS_MONO: usize = 3;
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

/// How a local BA iterates (the `[slam] local_ba` key).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LocalBaSchedule {
    /// ORB-SLAM2 (`Optimizer::LocalBundleAdjustment`): 5 Levenberg–Marquardt iterations with
    /// the Huber kernel, the outliers (χ² above 5.991 mono / 7.815 stereo, or behind the
    /// camera) deactivated, then 10 iterations without the kernel.
    #[default]
    OrbSlam2,
    /// ORB-SLAM3 (its visual `LocalBundleAdjustment`): one pass of 10 iterations with the
    /// Huber kernel, then the outliers removed; two thirds of ORB-SLAM2's iterations.
    OrbSlam3,
}

/// ORB-SLAM3's single local-BA pass (`optimizer.optimize(10)`).
const LBA_ORB_SLAM3_ITERATIONS: usize = 10;

/// The parameters local mapping needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MappingParams {
    /// Rectified stereo rig.
    pub rig: StereoRig,
    /// Descriptor thresholds.
    pub thresholds: MatchThresholds,
    /// Close/far depth threshold (metres, ORB-SLAM2 `ThDepth` · baseline).
    pub th_depth: f64,
    /// Monocular mode: no stereo depth (20 triangulation neighbours, keyframe culling counts
    /// every point, ORB-SLAM2's `mbMonocular`).
    pub monocular: bool,
    /// How the local BA iterates.
    pub local_ba: LocalBaSchedule,
}

/// Processes one keyframe (steps 1–4 of the module doc), taking the lock step by step.
pub fn process_keyframe(
    shared: &Shared,
    params: &MappingParams,
    new: NewKeyFrame,
) -> Result<MappingTiming> {
    let mut timing = MappingTiming::default();
    let t0 = Instant::now();
    {
        let mut st = shared.lock_as(LockRole::LocalMapping)?;
        if st.map.keyframe(new.kf).is_err() {
            // Culled before it was processed.
            return Ok(timing);
        }
        st.map.update_connections(new.kf)?;
        cull_recent_points(&mut st, new.seq, params.monocular)?;
        let created = crate::triangulation::create_new_map_points(
            &mut st.map,
            new.kf,
            &params.rig,
            &params.thresholds,
            params.monocular,
        )?;
        st.recent_points
            .extend(created.into_iter().map(|m| (m, new.seq)));
    }
    if shared.flags.queued.load(Ordering::SeqCst) > 0 {
        // ORB-SLAM2: fusion, BA and keyframe culling only when no keyframe waits.
        timing.local_map_ms = ms_since(t0);
        return Ok(timing);
    }
    {
        let mut st = shared.lock_as(LockRole::LocalMapping)?;
        crate::fusion::search_in_neighbours(&mut st.map, new.kf, &params.rig, &params.thresholds)?;
    }
    timing.local_map_ms = ms_since(t0);
    let t1 = Instant::now();
    let job = {
        let st = shared.lock_as(LockRole::LocalMapping)?;
        if st.map.num_keyframes() > 2 {
            Some(LocalBaJob::prepare(&st.map, new.kf, params.rig)?)
        } else {
            None
        }
    };
    if let Some(mut job) = job {
        shared.flags.abort_ba.store(false, Ordering::SeqCst);
        let (robust, refine) = job.solve(&shared.flags.abort_ba, params.local_ba)?;
        let p = &job.problem;
        tracing::debug!(
            keyframe = new.seq,
            free = p.pose_fixed.iter().filter(|f| !**f).count(),
            fixed = p.pose_fixed.iter().filter(|f| **f).count(),
            points = p.points.len(),
            observations = p.observations.len(),
            iterations = robust.iterations + refine.map_or(0, |r| r.iterations),
            robust_cost = format!("{:.0} -> {:.0}", robust.initial_cost, robust.final_cost),
            refine_cost = refine.map(|r| format!("{:.0} -> {:.0}", r.initial_cost, r.final_cost)),
            ms = ms_since(t1),
            "local BA"
        );
        let mut st = shared.lock_as(LockRole::LocalMapping)?;
        job.apply(&mut st.map)?;
    }
    timing.local_ba_ms = ms_since(t1);
    let t2 = Instant::now();
    {
        let mut st = shared.lock_as(LockRole::LocalMapping)?;
        cull_keyframes(&mut st, new.kf, params.th_depth, params.monocular)?;
    }
    timing.local_map_ms += ms_since(t2);
    Ok(timing)
}

/// The body of the mapping thread: processes keyframes until [`MapperMessage::Stop`] or the
/// channel closes; sends `(frame index, timing)` back per keyframe. The first error ends it.
pub fn run_mapper(
    shared: Arc<Shared>,
    params: MappingParams,
    inbox: Receiver<MapperMessage>,
    timings: Sender<(usize, MappingTiming)>,
) -> Result<()> {
    while let Ok(MapperMessage::KeyFrame(new)) = inbox.recv() {
        shared.pause();
        shared.flags.accept_keyframes.store(false, Ordering::SeqCst);
        // `queued` counts the keyframes still waiting, not the one being processed.
        shared.flags.queued.fetch_sub(1, Ordering::SeqCst);
        let timing = {
            // Not stopped by the loop closer while this keyframe is processed.
            let _running = shared
                .mapping_gate
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            process_keyframe(&shared, &params, new)?
        };
        // ORB-SLAM2: local mapping inserts each processed keyframe into the loop closer's queue.
        shared.hand_to_loop_closing(new.kf);
        // The tracker may be gone at shutdown; a lost timing is harmless.
        let _ = timings.send((new.frame, timing));
        if shared.flags.queued.load(Ordering::SeqCst) == 0 {
            shared.flags.accept_keyframes.store(true, Ordering::SeqCst);
        }
    }
    shared.flags.accept_keyframes.store(true, Ordering::SeqCst);
    Ok(())
}

/// ORB-SLAM2 `MapPointCulling` relative to keyframe number `now`; points created by later
/// keyframes (still queued in the threaded mode) are left for their turn.
fn cull_recent_points(st: &mut MapState, now: u32, monocular: bool) -> Result<()> {
    // Observations a point needs after CULL_AFTER_KFS keyframes: ORB-SLAM2 erases monocular
    // points seen by ≤ 2 keyframes (`cnThObs` = 2); stereo keeps this crate's < 2.
    let min_obs = if monocular { MIN_OBS_MONO } else { 2 };
    let recent = std::mem::take(&mut st.recent_points);
    let mut keep = Vec::with_capacity(recent.len());
    for (m, created) in recent {
        let Ok(p) = st.map.map_point(m) else {
            continue;
        };
        if created > now {
            keep.push((m, created));
            continue;
        }
        let age = now - created;
        if p.found_ratio() < MIN_FOUND_RATIO
            || (age >= CULL_AFTER_KFS && p.num_observations() < min_obs)
        {
            st.map.erase_map_point(m)?;
        } else if age < RECENT_KFS {
            keep.push((m, created));
        }
    }
    st.recent_points = keep;
    Ok(())
}

/// ORB-SLAM2 `KeyFrameCulling`, see the module doc (`monocular`: every point counts, not only
/// the close stereo ones). Only keyframes older than `kf` are candidates (never keyframe 0):
/// those are already processed.
fn cull_keyframes(st: &mut MapState, kf: KeyFrameId, th_depth: f64, monocular: bool) -> Result<()> {
    let candidates: Vec<KeyFrameId> = st
        .map
        .keyframe(kf)?
        .covisibles()
        .iter()
        .map(|&(k, _)| k)
        .filter(|&k| k.0 != 0 && k < kf)
        .collect();
    for k in candidates {
        let Ok(key) = st.map.keyframe(k) else {
            continue;
        };
        let (mut n_points, mut redundant) = (0usize, 0usize);
        for (i, m) in key.map_points().iter().enumerate() {
            let Some(m) = m else { continue };
            if !monocular
                && !key.features.stereo[i].is_some_and(|s| s.depth > 0.0 && s.depth < th_depth)
            {
                continue;
            }
            let Ok(mp) = st.map.map_point(*m) else {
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
                let okf = st.map.keyframe(o)?;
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
            let key = st.map.keyframe(k)?;
            if let Some(parent) = key.parent() {
                let T_c_parent = key.T_c_w.compose(&st.map.keyframe(parent)?.T_w_c());
                st.culled.insert(k, (parent, T_c_parent));
                st.map.erase_keyframe(k)?;
            }
        }
    }
    Ok(())
}

/// A local bundle adjustment copied out of the map (ORB-SLAM2 `LocalBundleAdjustment`).
#[derive(Debug, Clone)]
pub struct LocalBaJob {
    /// Keyframe of each pose of the problem.
    pose_ids: Vec<KeyFrameId>,
    /// Map point of each point of the problem.
    point_ids: Vec<MapPointId>,
    /// (keyframe, point) of each observation.
    obs_keys: Vec<(KeyFrameId, MapPointId)>,
    /// The problem.
    problem: BaProblem,
}

impl LocalBaJob {
    /// Builds the problem: `kf` and its covisibles free (keyframe 0 fixed), every other
    /// observer of their points fixed; the oldest local keyframe is held if nothing is fixed.
    pub fn prepare(map: &Map, kf: KeyFrameId, rig: StereoRig) -> Result<Self> {
        let mut local: Vec<KeyFrameId> = vec![kf];
        local.extend(map.keyframe(kf)?.covisibles().iter().map(|&(k, _)| k));
        local.sort();
        let local_set: BTreeSet<KeyFrameId> = local.iter().copied().collect();
        let mut points: BTreeSet<MapPointId> = BTreeSet::new();
        for &k in &local {
            points.extend(map.keyframe(k)?.map_points().iter().flatten().copied());
        }
        let mut fixed: BTreeSet<KeyFrameId> = BTreeSet::new();
        for m in &points {
            for &k in map.map_point(*m)?.observations().keys() {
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
            rig,
            poses: Vec::with_capacity(pose_ids.len()),
            pose_fixed,
            points: Vec::with_capacity(points.len()),
            observations: Vec::new(),
        };
        for k in &pose_ids {
            problem.poses.push(map.keyframe(*k)?.T_c_w);
        }
        let point_ids: Vec<MapPointId> = points.iter().copied().collect();
        let mut obs_keys: Vec<(KeyFrameId, MapPointId)> = Vec::new();
        for (j, m) in point_ids.iter().enumerate() {
            let mp = map.map_point(*m)?;
            problem.points.push(mp.p_w);
            for (&k, &i) in mp.observations() {
                let Some(&pi) = pose_index.get(&k) else {
                    continue;
                };
                let Some(o) = map.ba_observation(k, i, pi, j)? else {
                    continue;
                };
                problem.observations.push(o);
                obs_keys.push((k, *m));
            }
        }
        Ok(Self {
            pose_ids,
            point_ids,
            obs_keys,
            problem,
        })
    }

    /// Number of (free and fixed) poses and points of the problem.
    #[allow(dead_code)] // kept for diagnostics; nothing in the crate reads it
    pub fn size(&self) -> (usize, usize) {
        (self.pose_ids.len(), self.point_ids.len())
    }

    fn is_outlier(&self, k: usize) -> bool {
        let o = &self.problem.observations[k];
        self.problem
            .chi2(k)
            .is_none_or(|c| c > o.measurement.chi2_threshold())
    }

    /// Optimises (without touching the map) by `schedule`: ORB-SLAM2's robust stage, outliers
    /// deactivated, refinement (a raised `abort` skips the refinement, ORB-SLAM2 `bDoMore =
    /// false`), or ORB-SLAM3's single robust pass. [`Self::apply`] removes the outliers.
    pub fn solve(
        &mut self,
        abort: &AtomicBool,
        schedule: LocalBaSchedule,
    ) -> Result<(BaReport, Option<BaReport>)> {
        let robust = bundle_adjust_abortable(
            &mut self.problem,
            &BaOptions {
                max_iterations: match schedule {
                    LocalBaSchedule::OrbSlam2 => LBA_ROBUST_ITERATIONS,
                    LocalBaSchedule::OrbSlam3 => LBA_ORB_SLAM3_ITERATIONS,
                },
                ..BaOptions::default()
            },
            abort,
        )?;
        if abort.load(Ordering::SeqCst) || schedule == LocalBaSchedule::OrbSlam3 {
            return Ok((robust, None));
        }
        for k in 0..self.problem.observations.len() {
            if self.is_outlier(k) {
                self.problem.observations[k].active = false;
            }
            self.problem.observations[k].robust = false;
        }
        let refine = bundle_adjust_abortable(
            &mut self.problem,
            &BaOptions {
                max_iterations: LBA_REFINE_ITERATIONS,
                ..BaOptions::default()
            },
            abort,
        )?;
        Ok((robust, Some(refine)))
    }

    /// Writes the result back: free poses of keyframes still in the map, positions of points
    /// still in the map, and removes the observations that are outliers (if still there).
    pub fn apply(&self, map: &mut Map) -> Result<()> {
        for (i, k) in self.pose_ids.iter().enumerate() {
            if !self.problem.pose_fixed[i] {
                if let Ok(key) = map.keyframe_mut(*k) {
                    key.T_c_w = orthonormal(self.problem.poses[i]);
                }
            }
        }
        for (j, m) in self.point_ids.iter().enumerate() {
            if let Ok(p) = map.map_point_mut(*m) {
                p.p_w = self.problem.points[j];
            }
        }
        for (k, &(kf, m)) in self.obs_keys.iter().enumerate() {
            if self.is_outlier(k) && map.contains_point(m) {
                map.erase_observation(kf, m)?;
            }
        }
        for m in &self.point_ids {
            if map.contains_point(*m) {
                map.update_normal_and_depth(*m)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::synthetic::synthetic_problem;

    #[test]
    fn both_local_ba_schedules_converge_and_orb_slam3_runs_one_robust_pass() {
        let (_, problem) = synthetic_problem(5, 6, 400, 1.0, 4);
        let job = |problem| LocalBaJob {
            pose_ids: Vec::new(),
            point_ids: Vec::new(),
            obs_keys: Vec::new(),
            problem,
        };
        let stop = AtomicBool::new(false);
        let mut two = job(problem.clone());
        let (robust, refine) = two.solve(&stop, LocalBaSchedule::OrbSlam2).unwrap();
        assert!(robust.iterations <= LBA_ROBUST_ITERATIONS);
        let refine = refine.expect("ORB-SLAM2 refines without the kernel");
        assert!(refine.final_cost < robust.initial_cost);
        let mut three = job(problem);
        let (robust3, refine3) = three.solve(&stop, LocalBaSchedule::OrbSlam3).unwrap();
        assert!(refine3.is_none());
        assert!(robust3.iterations <= LBA_ORB_SLAM3_ITERATIONS);
        // The perturbed problem converges: the cost falls by more than 10x in both.
        assert!(
            robust3.final_cost < 0.1 * robust3.initial_cost,
            "{robust3:?}"
        );
        assert!(robust.final_cost < 0.1 * robust.initial_cost, "{robust:?}");
    }
}
