//! Loop detection and geometric verification (ORB-SLAM2 `LoopClosing::DetectLoop` and
//! `ComputeSim3`).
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

use super::{LoopClosing, LoopMatch};
use crate::bow::matching::BOW_MATCH_RATIO;
use crate::bow::search_by_bow;
use crate::frame::Grid;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::{nearest_candidate, project_in_frustum};
use crate::optim::pose_graph::{se3_of, sim3_of};
use crate::optim::{optimize_pose, Measurement, PoseObservation, PoseOptOptions};
use crate::Result;
use ssp_geometry::horn::{sim3_ransac, Sim3Problem, Sim3RansacParams};
use ssp_geometry::sim3_opt::{optimize_sim3, Sim3OptOptions};
use ssp_geometry::{Se3, Sim3, StereoRig, Vec2, Vec3};
use std::collections::BTreeSet;

/// Iterations of the guided refinement RANSAC.
const REFINE_ITERATIONS: usize = 50;

impl LoopClosing {
    /// `DetectLoop`: consistent candidates.
    pub(super) fn detect(&mut self, map: &Map, kf: KeyFrameId) -> Result<Vec<KeyFrameId>> {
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
    pub(super) fn verify(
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
                tracing::debug!(
                    "loop candidate {c:?} for {kf:?}: {} bow matches (< {})",
                    pairs.len(),
                    self.options.min_bow_matches
                );
                continue;
            }
            let Some((S_c1_c2, inliers)) = self.ransac(map, rig, kf, c, &pairs, None)? else {
                tracing::debug!(
                    "loop candidate {c:?} for {kf:?}: {} bow matches, no Sim3",
                    pairs.len()
                );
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
    pub(super) fn loop_points(&self, map: &Map, c: KeyFrameId) -> Result<Vec<MapPointId>> {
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
