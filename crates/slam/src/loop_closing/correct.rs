//! Loop correction and loop fusion (ORB-SLAM2 `LoopClosing::CorrectLoop` and
//! `SearchAndFuse`).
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

use super::global_ba::global_bundle_adjustment;
use super::{LoopClosing, LoopEvent, LoopMatch};
use crate::frame::Grid;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::{nearest_candidate, project_in_frustum};
use crate::optim::pose_graph::{optimize_essential_graph, se3_of, sim3_of, EssentialGraphInput};
use crate::Result;
use ssp_geometry::StereoRig;
use std::collections::{BTreeMap, BTreeSet};

/// Search radius factor of the loop fusion (ORB-SLAM2 `SearchAndFuse`: 4).
const FUSE_WINDOW: f64 = 4.0;

impl LoopClosing {
    /// `CorrectLoop`.
    pub(super) fn correct(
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
