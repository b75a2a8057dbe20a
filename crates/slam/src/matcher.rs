//! Descriptor matching guided by projection (ORB-SLAM2's `ORBmatcher`), for any descriptor kind.
//!
//! - [`search_by_projection_last`]: the map points of the last frame are projected with the
//!   predicted pose of the current frame; candidates are the current keypoints in a window of
//!   half size `th · s^l` (l = the last frame's octave) and within one octave; for a stereo
//!   keypoint the predicted right column `u − fx·b/z` must also agree within the window. The
//!   nearest descriptor wins if its distance is ≤ `high`.
//! - [`search_local_points`]: the local map points that pass the frustum test
//!   ([`project_in_frustum`]: in front, inside the image, distance in `[0.8 d_min, 1.2 d_max]`,
//!   viewing angle to the mean normal below 60°) are matched in a window of half size
//!   `th · r(cos) · s^l̂` around their projection, `r = 2.5` when the viewing direction is within
//!   ~3.6° of the normal, 4 otherwise, `l̂` the predicted octave; Lowe's ratio test (0.8 of the
//!   second best when it is on the same octave) as ORB-SLAM2.
//! - [`search_by_descriptor`]: brute-force nearest neighbour of the keyframe's map-point
//!   keypoints among the frame's keypoints (distance ≤ `low`, ratio 0.7). It replaces
//!   ORB-SLAM2's bag-of-words `SearchByBoW` for the reference-keyframe fallback (no vocabulary
//!   yet).
//! - [`search_by_mutual_nearest`]: the keyframe's map-point keypoints and the frame's keypoints
//!   that are each other's nearest descriptor, at distance ≤ `low` (the cross-checked matcher
//!   of Magic Leap's SuperPoint demo, `nn_match_two_way`, with its `nn_thresh` = 0.7 for
//!   SuperPoint). No ratio test: on repeated structure (facades of equal windows) the second
//!   nearest is often as close as the first and Lowe's test rejects right matches, which this
//!   keeps; the wrong ones it lets through are for a robust estimator (tracking runs PnP
//!   inside RANSAC on them).

use crate::descriptor::{DescriptorKind, DescriptorRef, Descriptors};
use crate::frame::Frame;
use crate::map::{KeyFrame, Map, MapPoint, MapPointId};
use ssp_geometry::{Se3, StereoRig, Vec2, Vec3};

/// Minimum cosine between the viewing ray and the mean normal (ORB-SLAM2: 0.5, i.e. 60°).
pub const MIN_VIEW_COS: f64 = 0.5;
/// Distance tolerances of the frustum test (ORB-SLAM2: 0.8 d_min, 1.2 d_max).
pub const DISTANCE_SLACK_MIN: f64 = 0.8;
/// See [`DISTANCE_SLACK_MIN`].
pub const DISTANCE_SLACK_MAX: f64 = 1.2;
/// ORB-SLAM2 `RadiusByViewingCos`: viewing cosine above which the narrow window is used.
const NARROW_VIEW_COS: f64 = 0.998;
/// Narrow window factor (ORB-SLAM2: 2.5).
const NARROW_RADIUS: f64 = 2.5;
/// Wide window factor (ORB-SLAM2: 4.0).
const WIDE_RADIUS: f64 = 4.0;
/// Lowe ratio in `SearchByProjection` for the local map (ORB-SLAM2: 0.8).
const LOCAL_MAP_RATIO: f32 = 0.8;
/// Lowe ratio of the reference-keyframe matching (ORB-SLAM2 `SearchByBoW`: 0.7).
const REFERENCE_RATIO: f32 = 0.7;

/// Descriptor-distance thresholds (ORB-SLAM2's `TH_HIGH`/`TH_LOW`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchThresholds {
    /// Loose threshold (projection-guided searches).
    pub high: f32,
    /// Strict threshold (unguided searches).
    pub low: f32,
}

impl MatchThresholds {
    /// ORB-SLAM2's values for ORB (Hamming on 256 bits: 100 / 50); for unit-norm float
    /// descriptors (SuperPoint) 0.9 / 0.7 in L2, 0.7 being Magic Leap's demo threshold (not tuned
    /// on SLAM sequences yet).
    pub fn for_kind(kind: DescriptorKind) -> Self {
        match kind {
            DescriptorKind::Binary => Self {
                high: 100.0,
                low: 50.0,
            },
            DescriptorKind::Float => Self {
                high: 0.9,
                low: 0.7,
            },
        }
    }

    /// The stereo-matching threshold `(high + low) / 2` (ORB-SLAM2 `thOrbDist`).
    pub fn stereo(&self) -> f32 {
        0.5 * (self.high + self.low)
    }
}

/// A map point's projection into a frame that passed the frustum test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    /// Pixel in the left image.
    pub uv: Vec2,
    /// Predicted right column.
    pub u_right: f64,
    /// Predicted octave.
    pub level: u32,
    /// Cosine of the viewing angle to the mean normal.
    pub view_cos: f64,
}

/// Frustum test of a map point for a camera at `T_c_w` (see the module doc).
pub fn project_in_frustum(
    map: &Map,
    mp: &MapPoint,
    T_c_w: &Se3,
    rig: &StereoRig,
) -> Option<Projection> {
    let p_c = T_c_w.transform_point(&mp.p_w);
    let uv = rig.left.project(&p_c)?;
    if !rig.left.contains(&uv, 0.0) {
        return None;
    }
    let o_w: Vec3 = T_c_w.inverse().translation;
    let po = mp.p_w - o_w;
    let dist = po.norm();
    if dist < DISTANCE_SLACK_MIN * mp.min_distance || dist > DISTANCE_SLACK_MAX * mp.max_distance {
        return None;
    }
    let view_cos = po.dot(&mp.normal) / dist;
    if view_cos < MIN_VIEW_COS {
        return None;
    }
    Some(Projection {
        uv,
        u_right: uv.x - rig.bf() / p_c.z,
        level: map.predict_scale(mp, dist),
        view_cos,
    })
}

/// Whether keypoint `i` of `frame` already holds a map point that some keyframe observes.
fn occupied(frame: &Frame, map: &Map, i: usize) -> bool {
    frame.map_points[i]
        .and_then(|m| map.map_point(m).ok())
        .is_some_and(|p| p.num_observations() > 0)
}

/// The candidate keypoint whose descriptor is nearest to `d_mp` (smallest distance, first one
/// on ties), skipping those `skip` rejects and those without a descriptor or a comparable one:
/// `(index, distance)`, or `None` when no candidate is left.
pub(crate) fn nearest_candidate(
    d_mp: &DescriptorRef<'_>,
    descriptors: &Descriptors,
    candidates: impl IntoIterator<Item = usize>,
    skip: impl Fn(usize) -> bool,
) -> Option<(usize, f32)> {
    let mut best: Option<(usize, f32)> = None;
    for i in candidates {
        if skip(i) {
            continue;
        }
        let Some(d) = descriptors.row(i) else {
            continue;
        };
        let dist = d_mp.distance(&d).unwrap_or(f32::INFINITY);
        if dist < best.map_or(f32::INFINITY, |b| b.1) {
            best = Some((i, dist));
        }
    }
    best
}

/// A match candidate: keypoint index, descriptor distance, octave.
type Candidate = (usize, f32, u8);

/// Best and second-best candidate `(index, distance, octave)` among `candidates`.
fn best_two(
    frame: &Frame,
    map: &Map,
    mp: &MapPoint,
    candidates: &[usize],
    u_right: Option<f64>,
    radius: f64,
) -> (Option<Candidate>, Option<Candidate>) {
    let mut best: Option<Candidate> = None;
    let mut second: Option<Candidate> = None;
    let d_mp = mp.descriptor.as_ref();
    for &i in candidates {
        if occupied(frame, map, i) {
            continue;
        }
        if let (Some(ur), Some(s)) = (u_right, frame.features.stereo[i]) {
            if (ur - s.u_right).abs() > radius {
                continue;
            }
        }
        let Some(d) = frame.features.descriptors.row(i) else {
            continue;
        };
        let dist = d_mp.distance(&d).unwrap_or(f32::INFINITY);
        let oct = frame.features.keypoints[i].octave;
        if best.is_none_or(|b| dist < b.1) {
            second = best;
            best = Some((i, dist, oct));
        } else if second.is_none_or(|s| dist < s.1) {
            second = Some((i, dist, oct));
        }
    }
    (best, second)
}

/// Projects the last frame's map points into `current` (pose `current.T_c_w`); returns the
/// number of new matches.
pub fn search_by_projection_last(
    current: &mut Frame,
    last: &Frame,
    map: &Map,
    rig: &StereoRig,
    th: f64,
    thresholds: &MatchThresholds,
) -> usize {
    let Some(T_c_w) = current.T_c_w else { return 0 };
    let mut n = 0;
    for (i, mp_id) in last.map_points.iter().enumerate() {
        let Some(mp_id) = *mp_id else { continue };
        if last.outliers[i] {
            continue;
        }
        let Ok(mp) = map.map_point(mp_id) else {
            continue;
        };
        let p_c = T_c_w.transform_point(&mp.p_w);
        let Some(uv) = rig.left.project(&p_c) else {
            continue;
        };
        if !rig.left.contains(&uv, 0.0) {
            continue;
        }
        let last_oct = u32::from(last.features.keypoints[i].octave);
        let radius = th * map.pyramid.scale(last_oct);
        let candidates = current.grid.features_in_area(
            &current.features.keypoints,
            uv.x,
            uv.y,
            radius,
            last_oct.saturating_sub(1),
            last_oct + 1,
        );
        let u_right = uv.x - rig.bf() / p_c.z;
        let (best, _) = best_two(current, map, mp, &candidates, Some(u_right), radius);
        if let Some((j, d, _)) = best {
            if d <= thresholds.high && current.map_points[j].is_none() {
                current.map_points[j] = Some(mp_id);
                n += 1;
            }
        }
    }
    n
}

/// Matches the local map points (with their frustum projections) into `frame`; returns the
/// number of new matches.
pub fn search_local_points(
    frame: &mut Frame,
    map: &Map,
    points: &[(MapPointId, Projection)],
    th: f64,
    thresholds: &MatchThresholds,
) -> usize {
    let mut n = 0;
    for &(mp_id, proj) in points {
        let Ok(mp) = map.map_point(mp_id) else {
            continue;
        };
        let r = if proj.view_cos > NARROW_VIEW_COS {
            NARROW_RADIUS
        } else {
            WIDE_RADIUS
        };
        let radius = th * r * map.pyramid.scale(proj.level);
        let candidates = frame.grid.features_in_area(
            &frame.features.keypoints,
            proj.uv.x,
            proj.uv.y,
            radius,
            proj.level.saturating_sub(1),
            proj.level,
        );
        let (best, second) = best_two(frame, map, mp, &candidates, Some(proj.u_right), radius);
        let Some((j, d, oct)) = best else { continue };
        if d > thresholds.high {
            continue;
        }
        if let Some((_, d2, oct2)) = second {
            if oct == oct2 && d > LOCAL_MAP_RATIO * d2 {
                continue;
            }
        }
        if frame.map_points[j].is_none() || !occupied(frame, map, j) {
            frame.map_points[j] = Some(mp_id);
            n += 1;
        }
    }
    n
}

/// Brute-force matching of the keyframe's map points into the frame (reference-keyframe
/// tracking); returns the number of matches.
pub fn search_by_descriptor(
    frame: &mut Frame,
    kf: &KeyFrame,
    map: &Map,
    thresholds: &MatchThresholds,
) -> usize {
    // Keep the closest of several keyframe points claiming one keypoint.
    let mut claims = Claims::new(frame.len());
    for (i, mp_id) in kf.map_points().iter().enumerate() {
        let Some(mp_id) = *mp_id else { continue };
        if !map.contains_point(mp_id) {
            continue;
        }
        let Some(dk) = kf.features.descriptors.row(i) else {
            continue;
        };
        let all = 0..frame.len();
        let table = &frame.features.descriptors;
        if let Some(m) = ratio_nearest(&dk, table, all, thresholds.low, REFERENCE_RATIO) {
            claims.offer(i, m);
        }
    }
    let pairs = claims.pairs();
    for &(i, j) in &pairs {
        frame.map_points[j] = kf.map_points()[i];
    }
    pairs.len()
}

/// Cross-checked matching of map points into the frame. The candidates are the keypoints of
/// the `sources` (each a descriptor table and its per-row map points: a keyframe, the last
/// frame) that observe a live map point, each map point once (its first row). Candidate `c`
/// and frame keypoint `j` are matched when each is the other's nearest descriptor and their
/// distance is ≤ `low`. Sets `frame.map_points[j]` and returns the number of matches
/// (one-to-one by construction).
pub fn search_by_mutual_nearest(
    frame: &mut Frame,
    sources: &[(&Descriptors, &[Option<MapPointId>])],
    map: &Map,
    low: f32,
) -> usize {
    let mut seen = std::collections::BTreeSet::new();
    let mut candidates = Vec::new();
    for (table, points) in sources {
        for (i, m) in points.iter().enumerate() {
            let Some(m) = *m else { continue };
            if !map.contains_point(m) || !seen.insert(m) {
                continue;
            }
            if let Some(d) = table.row(i) {
                candidates.push((d, m));
            }
        }
    }
    let frame_table = &frame.features.descriptors;
    let frame_rows: Vec<_> = (0..frame.len()).map(|j| frame_table.row(j)).collect();
    // d(c, j) for every pair, once: the nearest of each candidate and of each keypoint.
    let mut back = vec![(usize::MAX, f32::INFINITY); frame_rows.len()];
    let mut forward = Vec::with_capacity(candidates.len());
    for (c, (dc, _)) in candidates.iter().enumerate() {
        let mut best = (usize::MAX, f32::INFINITY);
        for (j, dj) in frame_rows.iter().enumerate() {
            let Some(dj) = dj else { continue };
            let d = dc.distance(dj).unwrap_or(f32::INFINITY);
            if d < best.1 {
                best = (j, d);
            }
            if d < back[j].1 {
                back[j] = (c, d);
            }
        }
        forward.push(best);
    }
    let mut n = 0;
    for (c, &(j, d)) in forward.iter().enumerate() {
        if j != usize::MAX && d <= low && back[j].0 == c {
            frame.map_points[j] = Some(candidates[c].1);
            n += 1;
        }
    }
    n
}

/// The row of `table` among `candidates` whose descriptor is nearest to `d1`, with its
/// distance, if that distance is at most `low` and at most `ratio` times the second nearest
/// (Lowe's ratio test, as in ORB-SLAM2's `SearchByBoW` and `SearchForTriangulation`).
pub(crate) fn ratio_nearest(
    d1: &DescriptorRef<'_>,
    table: &Descriptors,
    candidates: impl Iterator<Item = usize>,
    low: f32,
    ratio: f32,
) -> Option<(usize, f32)> {
    let (best, second) = nearest_two(d1, table, candidates);
    best.filter(|&(_, d)| d <= low && d <= ratio * second)
}

/// The row of `table` among `candidates` nearest to `d1` with its distance (`None` when no
/// candidate has a finite distance), and the second-nearest distance (∞ if none).
pub(crate) fn nearest_two(
    d1: &DescriptorRef<'_>,
    table: &Descriptors,
    candidates: impl Iterator<Item = usize>,
) -> (Option<(usize, f32)>, f32) {
    let (mut best, mut second) = ((usize::MAX, f32::INFINITY), f32::INFINITY);
    for j in candidates {
        let Some(d2) = table.row(j) else {
            continue;
        };
        let d = d1.distance(&d2).unwrap_or(f32::INFINITY);
        if d < best.1 {
            second = best.1;
            best = (j, d);
        } else if d < second {
            second = d;
        }
    }
    ((best.0 != usize::MAX).then_some(best), second)
}

/// Per keypoint `j` of a target, the closest source keypoint `i` that claimed it: a one-to-one
/// matching that keeps, for each target keypoint, the best of its claimants.
pub(crate) struct Claims(Vec<Option<(f32, usize)>>);

impl Claims {
    /// No claims on `n` target keypoints.
    pub(crate) fn new(n: usize) -> Self {
        Self(vec![None; n])
    }

    /// Source keypoint `i` claims target keypoint `j` at distance `d` (ignored when `j` is
    /// out of range).
    pub(crate) fn offer(&mut self, i: usize, (j, d): (usize, f32)) {
        if let Some(slot) = self.0.get_mut(j) {
            if slot.is_none_or(|b| d < b.0) {
                *slot = Some((d, i));
            }
        }
    }

    /// The kept pairs `(i, j)` in target order.
    pub(crate) fn pairs(self) -> Vec<(usize, usize)> {
        self.0
            .iter()
            .enumerate()
            .filter_map(|(j, b)| b.map(|(_, i)| (i, j)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::descriptor::Keypoint;
    use crate::map::{FrameFeatures, ScalePyramid};

    /// Unit-norm 3-D descriptors at pixels along a row.
    fn features(descriptors: &[[f32; 3]]) -> FrameFeatures {
        let n = descriptors.len();
        FrameFeatures {
            keypoints: (0..n)
                .map(|i| Keypoint {
                    x: 50.0 + 100.0 * i as f32,
                    y: 100.0,
                    score: 1.0,
                    octave: 0,
                    class: None,
                })
                .collect(),
            descriptors: Descriptors::Float {
                dim: 3,
                data: descriptors
                    .iter()
                    .flat_map(|d| {
                        let norm = d.iter().map(|x| x * x).sum::<f32>().sqrt();
                        d.map(|x| x / norm)
                    })
                    .collect(),
            },
            stereo: vec![None; n],
        }
    }

    /// A repeated structure: the frame holds two near-copies of keyframe point A's descriptor.
    /// Lowe's ratio test drops A; the cross-check keeps A with its nearer copy, keeps B, and
    /// drops C, whose nearest descriptor is farther than `low`.
    #[test]
    fn mutual_nearest_keeps_matches_that_the_ratio_test_drops_on_repeated_structure() {
        let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
        let kf_desc = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let kf = map
            .add_keyframe(0, 0.0, Se3::identity(), features(&kf_desc))
            .unwrap();
        let ids: Vec<MapPointId> = (0..3)
            .map(|i| {
                map.add_map_point(Vec3::new(i as f64, 0.0, 10.0), kf, i)
                    .unwrap()
            })
            .collect();
        // A' (0.05 from A), A'' (0.06: ratio 0.83 > 0.7), B' (0.1 from B), and one far from C.
        let frame_desc = [
            [1.0, 0.05, 0.0],
            [1.0, -0.06, 0.0],
            [0.0, 1.0, 0.1],
            [0.6, 0.6, -0.3],
        ];
        let th = MatchThresholds::for_kind(DescriptorKind::Float);
        let key = map.keyframe(kf).unwrap().clone();

        let mut frame = Frame::new(1, 0.1, 640, 480, features(&frame_desc)).unwrap();
        let ratio = search_by_descriptor(&mut frame, &key, &map, &th);
        assert_eq!(ratio, 1, "the ratio test keeps only B");
        assert_eq!(frame.map_points[2], Some(ids[1]));

        let mut frame = Frame::new(1, 0.1, 640, 480, features(&frame_desc)).unwrap();
        let sources = [(&key.features.descriptors, key.map_points())];
        let n = search_by_mutual_nearest(&mut frame, &sources, &map, th.low);
        assert_eq!(n, 2);
        assert_eq!(
            frame.map_points,
            vec![Some(ids[0]), None, Some(ids[1]), None]
        );
    }
}
