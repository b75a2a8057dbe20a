//! Relocalisation of a frame when tracking is lost (ORB-SLAM2 `Tracking::Relocalization`), and
//! the frame pose estimation it shares with tracking (EPnP RANSAC, pose-only optimisation).
//! The recovery from a motion-model prediction after a short outage is [`crate::recovery`].
//!
//! **Relocalisation** ([`relocalise`]): the frame's bag of words queries the keyframe database
//! ([`crate::place_recognition::PlaceRecognition::candidates`], no exclusion, no minimum score, as
//! `DetectRelocalizationCandidates`); for each candidate keyframe the frame's keypoints are
//! matched to the candidate's map points through the direct index (ratio 0.75, strict
//! threshold), ≥ [`RelocOptions::min_bow_matches`] (15); EPnP inside RANSAC
//! ([`ssp_geometry::pnp::pnp_ransac`], χ² 5.991, ≥ 10 inliers) gives a pose, refined by the
//! pose-only optimisation ([`crate::optim::optimize_pose`]: Huber, 4 rounds with outlier
//! re-classification). With fewer than [`RelocOptions::min_inliers`] (50) inliers the
//! candidate's remaining map points are searched by projection (window 10) and the pose is
//! optimised again; the frame is relocalised with ≥ 50 inliers. The caller then tracks the
//! local map as for a normal frame.

use crate::bow::matching::BOW_MATCH_RATIO;
use crate::bow::search_by_bow;
use crate::frame::Frame;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::{nearest_candidate, project_in_frustum, MatchThresholds};
use crate::optim::{optimize_pose, Measurement, PoseObservation, PoseOptOptions};
use crate::place_recognition::PlaceRecognition;
use crate::Result;
use rand::Rng;
use ssp_geometry::pnp::{pnp_ransac, PnpRansacParams};
use ssp_geometry::se3::orthonormal;
use ssp_geometry::{StereoRig, Vec2, Vec3};
use std::collections::BTreeSet;

/// Parameters of [`relocalise`] (defaults: ORB-SLAM2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelocOptions {
    /// Bag-of-words matches needed before PnP (15).
    pub min_bow_matches: usize,
    /// Inliers after PnP + pose optimisation needed to try the projection search (10).
    pub min_pnp_inliers: usize,
    /// Inliers needed for success (50).
    pub min_inliers: usize,
    /// Projection window of the extra search (10).
    pub projection_window: f64,
}

impl Default for RelocOptions {
    fn default() -> Self {
        Self {
            min_bow_matches: 15,
            min_pnp_inliers: 10,
            min_inliers: 50,
            projection_window: 10.0,
        }
    }
}

/// A successful relocalisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relocalised {
    /// The keyframe it was relocalised against.
    pub keyframe: KeyFrameId,
    /// Inliers of the final pose optimisation.
    pub inliers: usize,
}

/// Pose-only optimisation of the frame against its matches; outliers lose their match.
/// Returns the inlier count.
pub fn optimize_frame_pose(frame: &mut Frame, map: &Map, rig: &StereoRig) -> usize {
    optimize_frame_pose_with(frame, map, rig, true)
}

/// Pose-only optimisation ([`optimize_pose`]) of the frame from its current pose against its
/// keypoint → map-point matches (stereo measurements where the keypoint has a right match,
/// information `1/σ²` of its octave). The frame's outlier flags are reset; with `discard` an
/// outlier loses its match, otherwise it keeps it flagged in `frame.outliers` (ORB-SLAM2's
/// `mvbOutlier`, for tracking's later stages). Returns the inlier count; 0 without a pose.
pub fn optimize_frame_pose_with(
    frame: &mut Frame,
    map: &Map,
    rig: &StereoRig,
    discard: bool,
) -> usize {
    let Some(T) = frame.T_c_w else { return 0 };
    let mut idx = Vec::new();
    let mut obs = Vec::new();
    for (i, m) in frame.map_points.iter().enumerate() {
        let Some(m) = m else { continue };
        let Ok(mp) = map.map_point(*m) else { continue };
        let k = &frame.features.keypoints[i];
        let uv = Vec2::new(f64::from(k.x), f64::from(k.y));
        let measurement = match frame.features.stereo[i] {
            Some(s) => Measurement::Stereo(Vec3::new(uv.x, uv.y, s.u_right)),
            None => Measurement::Mono(uv),
        };
        idx.push(i);
        obs.push(PoseObservation {
            p_w: mp.p_w,
            measurement,
            information: map.pyramid.inv_sigma2(u32::from(k.octave)),
        });
    }
    let res = optimize_pose(rig, &T, &obs, &PoseOptOptions::default());
    frame.T_c_w = Some(orthonormal(res.T_c_w));
    frame.outliers.iter_mut().for_each(|o| *o = false);
    for (&i, &inl) in idx.iter().zip(&res.inliers) {
        if !inl {
            if discard {
                frame.map_points[i] = None;
            } else {
                frame.outliers[i] = true;
            }
        }
    }
    res.num_inliers
}

/// RANSAC parameters of [`pose_from_matches`] in tracking's reference-keyframe fallback:
/// ORB-SLAM2's relocalisation values except the assumed inlier ratio, 0.2 instead of 0.5, so
/// that the iteration count (≤ 300) suffices for the low inlier ratios of unguided descriptor
/// matching (with 0.5 a 40 % inlier ratio fails one time in six).
pub fn tracking_pnp_params() -> PnpRansacParams {
    PnpRansacParams {
        epsilon: 0.2,
        ..PnpRansacParams::default()
    }
}

/// EPnP inside RANSAC ([`pnp_ransac`] with `params`) on the frame's current keypoint →
/// map-point matches, then the pose-only optimisation from the RANSAC pose: the frame keeps
/// the pose and the inlier matches and the inlier count is returned. `None` (the frame's
/// matches cleared, its pose untouched) when RANSAC finds no consensus of
/// [`PnpRansacParams::min_inliers`]. Unlike the optimisation alone it needs no initial guess
/// and tolerates a majority of wrong matches.
pub fn pose_from_matches<R: Rng>(
    frame: &mut Frame,
    map: &Map,
    rig: &StereoRig,
    params: &PnpRansacParams,
    rng: &mut R,
) -> Result<Option<usize>> {
    let mut matches = Vec::new();
    let mut p_w = Vec::new();
    let mut uv = Vec::new();
    let mut sigma2 = Vec::new();
    for (i, m) in frame.map_points.iter().enumerate() {
        let Some(m) = *m else { continue };
        let Ok(mp) = map.map_point(m) else { continue };
        let k = &frame.features.keypoints[i];
        matches.push((i, m));
        p_w.push(mp.p_w);
        uv.push(Vec2::new(f64::from(k.x), f64::from(k.y)));
        sigma2.push(1.0 / map.pyramid.inv_sigma2(u32::from(k.octave)));
    }
    frame.map_points.iter_mut().for_each(|m| *m = None);
    // Too few matches or no consensus: `pnp_ransac` says which; either way no pose.
    let Ok(pnp) = pnp_ransac(&rig.left, &p_w, &uv, &sigma2, params, rng) else {
        return Ok(None);
    };
    for (&(i, m), &inl) in matches.iter().zip(&pnp.inliers) {
        if inl {
            frame.map_points[i] = Some(m);
        }
    }
    frame.T_c_w = Some(pnp.T_c_w);
    Ok(Some(optimize_frame_pose(frame, map, rig)))
}

/// Projects the map points of `kf` not yet matched into the frame (window `th` × scale) and
/// matches the free keypoints (ORB-SLAM2's `SearchByProjection(F, KF, found, th, ORBdist)`).
fn search_keyframe_points(
    frame: &mut Frame,
    map: &Map,
    kf: KeyFrameId,
    rig: &StereoRig,
    th: f64,
    max_distance: f32,
) -> Result<usize> {
    let Some(T) = frame.T_c_w else { return Ok(0) };
    let key = map.keyframe(kf)?;
    let found: BTreeSet<MapPointId> = frame.map_points.iter().flatten().copied().collect();
    let mut n = 0;
    for m in key.map_points().iter().flatten() {
        if found.contains(m) {
            continue;
        }
        let Ok(mp) = map.map_point(*m) else { continue };
        let Some(proj) = project_in_frustum(map, mp, &T, rig) else {
            continue;
        };
        let radius = th * map.pyramid.scale(proj.level);
        let idx = frame.grid.features_in_area(
            &frame.features.keypoints,
            proj.uv.x,
            proj.uv.y,
            radius,
            proj.level.saturating_sub(1),
            proj.level + 1,
        );
        let best = nearest_candidate(
            &mp.descriptor.as_ref(),
            &frame.features.descriptors,
            idx,
            |i| frame.map_points[i].is_some(),
        );
        if let Some((i, dist)) = best {
            if dist <= max_distance {
                frame.map_points[i] = Some(*m);
                n += 1;
            }
        }
    }
    Ok(n)
}

/// Relocalises `frame` against the keyframe database (see the module doc). On success the
/// frame holds its pose and inlier matches.
#[allow(clippy::too_many_arguments)]
pub fn relocalise<R: Rng>(
    frame: &mut Frame,
    map: &Map,
    places: &PlaceRecognition,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
    options: &RelocOptions,
    rng: &mut R,
) -> Result<Option<Relocalised>> {
    if frame.is_empty() || places.is_empty() {
        return Ok(None);
    }
    let (bow, fv) = places.transform(&frame.features.descriptors)?;
    let candidates = places.candidates(map, &bow, &BTreeSet::new(), 0.0);
    let descriptors = frame.features.descriptors.clone();
    let rows = descriptors.rows();
    // The best of each stage over the candidates, for the debug log of a failure.
    let (mut best_bow, mut best_pnp, mut best_final) = (0, 0, 0);
    for &c in &candidates {
        let Some((_, fv_c)) = places.get(c) else {
            continue;
        };
        let key = map.keyframe(c)?;
        let rows_c = key.features.descriptors.rows();
        let raw = search_by_bow(&fv, &rows, fv_c, &rows_c, thresholds.low, BOW_MATCH_RATIO)?;
        let matches: Vec<(usize, MapPointId)> = raw
            .iter()
            .filter_map(|m| {
                let p = key.map_points().get(m.b).copied().flatten()?;
                map.contains_point(p).then_some((m.a, p))
            })
            .collect();
        best_bow = best_bow.max(matches.len());
        if matches.len() < options.min_bow_matches {
            continue;
        }
        frame.map_points.iter_mut().for_each(|m| *m = None);
        for &(i, m) in &matches {
            frame.map_points[i] = Some(m);
        }
        let pnp = PnpRansacParams::default();
        let Some(mut n) = pose_from_matches(frame, map, rig, &pnp, rng)? else {
            continue;
        };
        best_pnp = best_pnp.max(n);
        if n < options.min_pnp_inliers {
            continue;
        }
        if n < options.min_inliers {
            search_keyframe_points(
                frame,
                map,
                c,
                rig,
                options.projection_window,
                thresholds.high,
            )?;
            n = optimize_frame_pose(frame, map, rig);
        }
        best_final = best_final.max(n);
        if n >= options.min_inliers {
            return Ok(Some(Relocalised {
                keyframe: c,
                inliers: n,
            }));
        }
    }
    tracing::debug!(
        frame = frame.index,
        keypoints = frame.features.keypoints.len(),
        candidates = candidates.len(),
        // Evaluated only when the debug log is on.
        candidate_frames = ?candidates
            .iter()
            .filter_map(|&c| map.keyframe(c).ok().map(|k| k.frame_index))
            .collect::<Vec<_>>(),
        best_bow_matches = best_bow,
        best_pnp_inliers = best_pnp,
        best_inliers = best_final,
        "relocalisation failed"
    );
    frame.map_points.iter_mut().for_each(|m| *m = None);
    frame.T_c_w = None;
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::descriptor::{Descriptors, Keypoint};
    use crate::map::{FrameFeatures, ScalePyramid};
    use crate::optim::synthetic::kitti_rig;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use ssp_geometry::{so3, Se3};

    fn features(uv: &[Vec2]) -> FrameFeatures {
        FrameFeatures {
            keypoints: uv
                .iter()
                .map(|p| Keypoint {
                    x: p.x as f32,
                    y: p.y as f32,
                    score: 1.0,
                    octave: 0,
                    class: None,
                })
                .collect(),
            descriptors: Descriptors::Float {
                dim: 1,
                data: vec![0.0; uv.len()],
            },
            stereo: vec![None; uv.len()],
        }
    }

    /// A keyframe at the origin seeing 120 points, and a frame 1 m ahead and turned by 10°
    /// (a pose the optimisation from the keyframe's pose does not reach) whose matches are
    /// right for 40 % of its keypoints and wrong for the rest.
    #[test]
    fn pnp_recovers_the_pose_from_mostly_wrong_matches() {
        let rig = kitti_rig();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
        let T_c_w = Se3::new(
            so3::exp(&Vec3::new(0.0, 10f64.to_radians(), 0.0)),
            Vec3::new(0.3, 0.0, -1.0),
        );
        let mut points = Vec::new();
        while points.len() < 120 {
            let p = Vec3::new(
                rng.random_range(-8.0..8.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(6.0..40.0),
            );
            if let (Some(a), Some(b)) = (
                rig.left.project(&p),
                rig.left.project(&T_c_w.transform_point(&p)),
            ) {
                if rig.left.contains(&a, 2.0) && rig.left.contains(&b, 2.0) {
                    points.push((p, a, b));
                }
            }
        }
        let kf_uv: Vec<Vec2> = points.iter().map(|t| t.1).collect();
        let kf = map
            .add_keyframe(0, 0.0, Se3::identity(), features(&kf_uv))
            .unwrap();
        let ids: Vec<MapPointId> = points
            .iter()
            .enumerate()
            .map(|(i, t)| map.add_map_point(t.0, kf, i).unwrap())
            .collect();
        let frame_uv: Vec<Vec2> = points.iter().map(|t| t.2).collect();
        let (w, h) = (rig.left.width as usize, rig.left.height as usize);
        let mut frame = Frame::new(1, 0.1, w, h, features(&frame_uv)).unwrap();
        let n = ids.len();
        for (i, m) in frame.map_points.iter_mut().enumerate() {
            // Keypoints 0, 5, 10, …: right, one in 2.5; the others another point's id.
            let right = (i * 2) % 5 == 0;
            *m = Some(if right { ids[i] } else { ids[(i + 37) % n] });
        }
        let right = (0..n).filter(|i| (i * 2) % 5 == 0).count();
        frame.T_c_w = Some(Se3::identity());
        let params = tracking_pnp_params();
        let inliers = pose_from_matches(&mut frame, &map, &rig, &params, &mut rng)
            .unwrap()
            .expect("a pose");
        assert!(
            inliers >= right * 9 / 10,
            "{inliers} of {right} right matches"
        );
        let T = frame.T_c_w.unwrap();
        let dt = (T.translation - T_c_w.translation).norm();
        let dr = T.compose(&T_c_w.inverse()).rotation_angle();
        assert!(dt < 0.02 && dr < 1e-3, "pose off by {dt} m, {dr} rad");
        for (i, m) in frame.map_points.iter().enumerate() {
            if let Some(m) = m {
                assert_eq!(*m, ids[i], "a wrong match kept at keypoint {i}");
            }
        }

        // Only wrong matches: no pose, no matches left, the pose untouched.
        let mut frame = Frame::new(2, 0.2, w, h, features(&frame_uv)).unwrap();
        for (i, m) in frame.map_points.iter_mut().enumerate() {
            *m = Some(ids[(i + 37) % n]);
        }
        frame.T_c_w = Some(Se3::identity());
        let r = pose_from_matches(&mut frame, &map, &rig, &params, &mut rng).unwrap();
        assert_eq!(r, None, "a pose from wrong matches");
        assert_eq!(frame.T_c_w, Some(Se3::identity()));
        assert!(frame.map_points.iter().all(Option::is_none));
    }
}
