//! Global bundle adjustment after a loop (ORB-SLAM2 `Optimizer::GlobalBundleAdjustemnt` and
//! `LoopClosing::RunGlobalBundleAdjustment`).
//!
//! **Problem**: every live keyframe (the first one fixed, the gauge) and every observed map
//! point, the robust reprojection cost `Σ ρ(rᵀ Ω r)` of [`crate::optim::ba`] minimised by
//! Levenberg–Marquardt ([`GlobalBaJob::solve`], 10 iterations after a loop); optimised
//! rotations are re-orthonormalised ([`ssp_geometry::se3::orthonormal`]).
//!
//! **Inline** ([`global_bundle_adjustment`], the deterministic mode): the result is written
//! back at once. **In the background** ([`GlobalBaJob`]): the problem is a snapshot taken under
//! the map lock and optimised without it, then [`merge_global_ba`] merges it into the map that
//! kept changing meanwhile, from the roots of the spanning tree down: snapshot keyframes take
//! their optimised pose, keyframes created meanwhile are corrected as their parent `p` was,
//! `T_c_w,corr = T_c_w · T_w_p · T_p_w,corr`; snapshot points take their optimised position,
//! other points move with their reference keyframe `r`, `p_w ← T_r_w,corr⁻¹ · T_r_w,before ·
//! p_w`. Each background run is reported as a [`GlobalBaReport`].

use crate::map::{KeyFrameId, Map, MapPointId};
use crate::optim::{bundle_adjust_abortable, BaOptions, BaProblem, BaReport};
use crate::{Result, SlamError};
use ssp_geometry::se3::orthonormal;
use ssp_geometry::{Se3, StereoRig, Vec3};
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::AtomicBool;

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
