//! Fusion of duplicate map points between a new keyframe and its neighbours (after ORB-SLAM2's
//! `LocalMapping::SearchInNeighbors` and `ORBmatcher::Fuse`).
//!
//! Targets: the 10 best covisibles of the new keyframe `K` and the 5 best covisibles of each of
//! them (ORB-SLAM2 stereo: 10 and 5). Both directions are fused: the map points of `K` into
//! every target, then the map points of all targets into `K`.
//!
//! Fusing a point `X` (world) into a keyframe `T` (pose `T_c_w`): `p_c = T_c_w X` must be in
//! front (`z > 0`) and project inside the image at `(u, v)`; its distance `d = ‖X − O‖` must
//! lie in `[0.8 d_min, 1.2 d_max]` and its viewing cosine to the mean normal be ≥ 0.5; with the
//! predicted octave `l̂`, the candidates are the keypoints within `3 · s^l̂` px and of octave
//! `l̂ − 1` or `l̂`. A candidate `i` must agree with the projection: with
//! `e = (u − u_i, v − v_i[, u_R − u_R,i])`, `‖e‖² · s^{−2 l_i} ≤ 7.815` for a stereo keypoint
//! (right column `u_R = u − fx·b/z`), `≤ 5.991` for a mono one (χ² 95 %, 3 and 2 dof). The
//! nearest descriptor among them wins if its distance is ≤ `low` (ORB-SLAM2 `TH_LOW`). Then, if
//! the keypoint already holds a point `Y ≠ X`, the one with fewer observations is replaced by
//! the other ([`Map::replace_map_point`]); otherwise `T` gains the observation of `X`.
//! Finally the descriptors and normals of `K`'s points and `K`'s covisibility are updated.

use crate::frame::Grid;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::{MatchThresholds, DISTANCE_SLACK_MAX, DISTANCE_SLACK_MIN, MIN_VIEW_COS};
use crate::optim::{CHI2_MONO, CHI2_STEREO};
use crate::Result;
use ssp_geometry::{StereoRig, Vec3};
use std::collections::BTreeSet;

/// Best covisibles of the new keyframe searched (ORB-SLAM2 stereo: 10).
pub const FIRST_NEIGHBOURS: usize = 10;
/// Best covisibles of each of them added (ORB-SLAM2: 5).
pub const SECOND_NEIGHBOURS: usize = 5;
/// Search radius factor (ORB-SLAM2 `Fuse`: th = 3).
pub const FUSE_RADIUS: f64 = 3.0;

/// What a fusion pass did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FuseReport {
    /// Observations added to existing points.
    pub added: usize,
    /// Duplicate points merged into another.
    pub merged: usize,
}

/// `SearchInNeighbors` for keyframe `kf` (see the module doc).
pub fn search_in_neighbours(
    map: &mut Map,
    kf: KeyFrameId,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
) -> Result<FuseReport> {
    let mut targets: BTreeSet<KeyFrameId> = BTreeSet::new();
    let first = map.keyframe(kf)?.best_covisibles(FIRST_NEIGHBOURS);
    for &n in &first {
        if n == kf {
            continue;
        }
        targets.insert(n);
        if let Ok(nk) = map.keyframe(n) {
            for m in nk.best_covisibles(SECOND_NEIGHBOURS) {
                if m != kf {
                    targets.insert(m);
                }
            }
        }
    }
    let mut report = FuseReport::default();
    // Direction 1: the new keyframe's points into each target.
    for &t in &targets {
        let points: Vec<MapPointId> = map
            .keyframe(kf)?
            .map_points()
            .iter()
            .flatten()
            .copied()
            .collect();
        let r = fuse_into(map, t, &points, rig, thresholds)?;
        report.added += r.added;
        report.merged += r.merged;
    }
    // Direction 2: the targets' points into the new keyframe.
    let mut candidates: BTreeSet<MapPointId> = BTreeSet::new();
    for &t in &targets {
        if let Ok(tk) = map.keyframe(t) {
            candidates.extend(tk.map_points().iter().flatten().copied());
        }
    }
    let candidates: Vec<MapPointId> = candidates.into_iter().collect();
    let r = fuse_into(map, kf, &candidates, rig, thresholds)?;
    report.added += r.added;
    report.merged += r.merged;
    // Update the new keyframe's points and its connections.
    let points: Vec<MapPointId> = map
        .keyframe(kf)?
        .map_points()
        .iter()
        .flatten()
        .copied()
        .collect();
    for m in points {
        if map.contains_point(m) {
            map.compute_descriptor(m)?;
            map.update_normal_and_depth(m)?;
        }
    }
    map.update_connections(kf)?;
    Ok(report)
}

/// `Fuse(T, points)`: projects each point into keyframe `target` (module doc).
pub fn fuse_into(
    map: &mut Map,
    target: KeyFrameId,
    points: &[MapPointId],
    rig: &StereoRig,
    thresholds: &MatchThresholds,
) -> Result<FuseReport> {
    let mut report = FuseReport::default();
    let (T_c_w, grid) = {
        let tk = map.keyframe(target)?;
        (
            tk.T_c_w,
            Grid::new(
                &tk.features.keypoints,
                rig.left.width as usize,
                rig.left.height as usize,
            ),
        )
    };
    let o_w: Vec3 = T_c_w.inverse().translation;
    for &m in points {
        let Some(best) = find_match(map, target, m, &T_c_w, &o_w, &grid, rig, thresholds)? else {
            continue;
        };
        let existing = map.keyframe(target)?.map_points()[best];
        match existing {
            Some(y) if y != m && map.contains_point(y) => {
                let (nx, ny) = (
                    map.map_point(m)?.num_observations(),
                    map.map_point(y)?.num_observations(),
                );
                if ny >= nx {
                    map.replace_map_point(m, y)?;
                } else {
                    map.replace_map_point(y, m)?;
                }
                report.merged += 1;
            }
            Some(_) => {}
            None => {
                map.add_observation(target, best, m)?;
                report.added += 1;
            }
        }
    }
    Ok(report)
}

/// The keypoint of `target` that point `m` fuses with, if any.
#[allow(clippy::too_many_arguments)]
fn find_match(
    map: &Map,
    target: KeyFrameId,
    m: MapPointId,
    T_c_w: &ssp_geometry::Se3,
    o_w: &Vec3,
    grid: &Grid,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
) -> Result<Option<usize>> {
    let Ok(mp) = map.map_point(m) else {
        return Ok(None);
    };
    if mp.observations().contains_key(&target) {
        return Ok(None);
    }
    let p_c = T_c_w.transform_point(&mp.p_w);
    if p_c.z <= 0.0 {
        return Ok(None);
    }
    let Some(uv) = rig.left.project(&p_c) else {
        return Ok(None);
    };
    if !rig.left.contains(&uv, 0.0) {
        return Ok(None);
    }
    let po = mp.p_w - o_w;
    let dist = po.norm();
    if dist < DISTANCE_SLACK_MIN * mp.min_distance || dist > DISTANCE_SLACK_MAX * mp.max_distance {
        return Ok(None);
    }
    if po.dot(&mp.normal) < MIN_VIEW_COS * dist {
        return Ok(None);
    }
    let level = map.predict_scale(mp, dist);
    let radius = FUSE_RADIUS * map.pyramid.scale(level);
    let tk = map.keyframe(target)?;
    let kps = &tk.features.keypoints;
    let candidates = grid.features_in_area(kps, uv.x, uv.y, radius, level.saturating_sub(1), level);
    let u_right = uv.x - rig.bf() / p_c.z;
    let d_mp = mp.descriptor.as_ref();
    let mut best: Option<(usize, f32)> = None;
    for i in candidates {
        let kp = &kps[i];
        let inv_sigma2 = map.pyramid.inv_sigma2(u32::from(kp.octave));
        let (ex, ey) = (uv.x - f64::from(kp.x), uv.y - f64::from(kp.y));
        let e2 = match tk.features.stereo[i] {
            Some(s) => {
                let er = u_right - s.u_right;
                (ex * ex + ey * ey + er * er) * inv_sigma2 > CHI2_STEREO
            }
            None => (ex * ex + ey * ey) * inv_sigma2 > CHI2_MONO,
        };
        if e2 {
            continue;
        }
        let Some(d) = tk.features.descriptors.row(i) else {
            continue;
        };
        let dist = d_mp.distance(&d).unwrap_or(f32::INFINITY);
        if best.is_none_or(|b| dist < b.1) {
            best = Some((i, dist));
        }
    }
    Ok(best.filter(|b| b.1 <= thresholds.low).map(|b| b.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::descriptor::{Descriptors, Keypoint};
    use crate::map::{FrameFeatures, ScalePyramid};
    use nalgebra::Vector6;
    use ssp_geometry::{PinholeCamera, Se3};

    const N: usize = 40;
    const DIM: usize = 8;

    fn rig() -> StereoRig {
        StereoRig::new(
            PinholeCamera::new(700.0, 700.0, 600.0, 180.0, 1241, 376).unwrap(),
            0.5,
        )
        .unwrap()
    }

    /// World points spread in front of both cameras, 8–20 m away.
    fn points() -> Vec<Vec3> {
        (0..N)
            .map(|j| {
                let a = j as f64;
                Vec3::new(
                    (a * 0.37).sin() * 4.0,
                    (a * 0.53).cos() * 1.5,
                    8.0 + (a * 0.31) % 12.0,
                )
            })
            .collect()
    }

    /// Keypoints of camera `T_c_w` at the exact projections; descriptor `j` = unit vector-ish
    /// code unique to point `j` (same in both keyframes).
    fn features(T_c_w: &Se3) -> FrameFeatures {
        let rig = rig();
        let mut keypoints = Vec::new();
        let mut data = Vec::new();
        for (j, p) in points().iter().enumerate() {
            let uv = rig.left.project(&T_c_w.transform_point(p)).unwrap();
            keypoints.push(Keypoint {
                x: uv.x as f32,
                y: uv.y as f32,
                score: 1.0,
                octave: 0,
                class: None,
            });
            data.extend((0..DIM).map(|d| if d == j % DIM { 1.0 } else { (j / DIM) as f32 }));
        }
        FrameFeatures {
            keypoints,
            descriptors: Descriptors::Float { dim: DIM, data },
            stereo: vec![None; N],
        }
    }

    #[test]
    fn duplicates_merge_and_missing_observations_are_added() {
        let T_a = Se3::identity();
        let T_b = Se3::exp(&Vector6::new(0.0, 0.0, 1.0, 0.0, 0.0, 0.0)).inverse();
        let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
        let a = map.add_keyframe(0, 0.0, T_a, features(&T_a)).unwrap();
        let b = map.add_keyframe(1, 0.1, T_b, features(&T_b)).unwrap();
        let pts = points();
        for (j, p) in pts.iter().enumerate() {
            let m = map.add_map_point(*p, a, j).unwrap();
            match j {
                // Shared: seen by both (the covisibility edge).
                0..20 => map.add_observation(b, j, m).unwrap(),
                // Duplicated: B made its own point for the same keypoint.
                20..30 => {
                    let d = map
                        .add_map_point(*p + Vec3::new(0.0, 0.0, 0.05), b, j)
                        .unwrap();
                    map.update_normal_and_depth(d).unwrap();
                    map.compute_descriptor(d).unwrap();
                }
                // Missed: B's keypoint holds no point.
                _ => {}
            }
            map.update_normal_and_depth(m).unwrap();
            map.compute_descriptor(m).unwrap();
        }
        map.update_connections(a).unwrap();
        map.update_connections(b).unwrap();
        assert_eq!(map.num_map_points(), 50);
        let th = MatchThresholds::for_kind(crate::descriptor::DescriptorKind::Float);
        let r = search_in_neighbours(&mut map, b, &rig(), &th).unwrap();
        assert_eq!(r.merged, 10, "{r:?}");
        assert_eq!(r.added, 10, "{r:?}");
        assert_eq!(map.num_map_points(), 40);
        let kb = map.keyframe(b).unwrap();
        for (j, m) in kb.map_points().iter().enumerate() {
            let m = m.unwrap_or_else(|| panic!("keypoint {j} of B without a point"));
            let obs = map.map_point(m).unwrap().observations();
            assert_eq!(obs.get(&a), Some(&j), "point {j}");
            assert_eq!(obs.get(&b), Some(&j), "point {j}");
        }
        assert_eq!(map.keyframe(a).unwrap().weight(b), N);
    }
}
