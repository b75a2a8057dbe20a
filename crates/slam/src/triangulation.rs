//! New map points between a new keyframe and its covisible keyframes (after ORB-SLAM2's
//! `LocalMapping::CreateNewMapPoints`, stereo case).
//!
//! For each stereo keypoint `i` of the new keyframe 1 that has no map point, its stereo
//! back-projection `X = T_w_c1 · z·K⁻¹(u, v, 1)` is projected into each of the 10 best
//! covisible keyframes 2 (skipped when the two centres are closer than the baseline); the
//! unmatched keypoints of 2 within [`SEARCH_WINDOW`]·s^l px are compared by descriptor
//! (≤ `low`, Lowe ratio [`RATIO`] as ORB-SLAM2's `SearchForTriangulation`). For a match, with
//! `cos θ_rays` the cosine of the parallax of the two bearing rays and `cos θ_stereo =
//! cos(2 atan2(b/2, z))` that of the stereo pair:
//! - `cos θ_rays < min(cos θ_stereo₁, cos θ_stereo₂)` and `cos θ_rays > 0`: linear (DLT)
//!   triangulation — the smallest right singular vector of
//!   `[x₁ P₁⁽³⁾ − P₁⁽¹⁾; y₁ P₁⁽³⁾ − P₁⁽²⁾; x₂ P₂⁽³⁾ − P₂⁽¹⁾; y₂ P₂⁽³⁾ − P₂⁽²⁾]` on normalised
//!   coordinates, `P = [R | t]`;
//! - otherwise the stereo back-projection of the keyframe with the larger stereo parallax.
//!
//! The point is kept if it is in front of both cameras, its χ² in both (mono 5.991, stereo
//! 7.815, σ² of the octave) passes, and the distance ratio is consistent with the octaves:
//! `d₂/d₁ · 1.5 s ≥ s^l₁ / s^l₂` and `d₂/d₁ ≤ 1.5 s · s^l₁ / s^l₂`.
//! Keypoints without a stereo match (mono) are not triangulated yet (needs an epipolar search).

use crate::map::{KeyFrame, KeyFrameId, Map, MapPointId};
use crate::matcher::MatchThresholds;
use crate::optim::{CHI2_MONO, CHI2_STEREO};
use crate::Result;
use nalgebra::{Matrix3x4, Matrix4};
use ssp_geometry::{Se3, StereoRig, Vec2, Vec3};

/// Covisible keyframes searched (ORB-SLAM2 stereo: 10).
pub const NEIGHBOURS: usize = 10;
/// Half size of the search window around the predicted position, in pixels at octave 0.
pub const SEARCH_WINDOW: f64 = 10.0;
/// Lowe ratio (ORB-SLAM2 `SearchForTriangulation`: 0.6).
pub const RATIO: f32 = 0.6;
/// Scale-consistency slack (ORB-SLAM2: 1.5 · scale factor).
const RATIO_FACTOR_SLACK: f64 = 1.5;

/// Creates the new points; returns their ids.
pub fn create_new_map_points(
    map: &mut Map,
    kf: KeyFrameId,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
) -> Result<Vec<MapPointId>> {
    let neighbours = map.keyframe(kf)?.best_covisibles(NEIGHBOURS);
    let mut created = Vec::new();
    for n in neighbours {
        let (k1, k2) = (map.keyframe(kf)?, map.keyframe(n)?);
        if (k1.camera_center() - k2.camera_center()).norm() < rig.baseline {
            continue;
        }
        let matches = search_pairs(map, k1, k2, rig, thresholds);
        let mut new_points = Vec::new();
        for (i1, i2) in matches {
            let (k1, k2) = (map.keyframe(kf)?, map.keyframe(n)?);
            if let Some(p) = triangulate_pair(map, k1, i1, k2, i2, rig) {
                new_points.push((i1, i2, p));
            }
        }
        for (i1, i2, p_w) in new_points {
            // The slots may have been filled by an earlier neighbour.
            let free1 = map.keyframe(kf)?.map_points()[i1].is_none();
            let free2 = map.keyframe(n)?.map_points()[i2].is_none();
            if !(free1 && free2) {
                continue;
            }
            let m = map.add_map_point(p_w, kf, i1)?;
            map.add_observation(n, i2, m)?;
            map.compute_descriptor(m)?;
            map.update_normal_and_depth(m)?;
            created.push(m);
        }
    }
    Ok(created)
}

/// Guided matches `(i1, i2)` of unmatched stereo keypoints of `k1` with unmatched keypoints of
/// `k2`.
fn search_pairs(
    map: &Map,
    k1: &KeyFrame,
    k2: &KeyFrame,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
) -> Vec<(usize, usize)> {
    let T_w_c1 = k1.T_w_c();
    let mut best_for_2: Vec<Option<(f32, usize)>> = vec![None; k2.features.len()];
    for i in 0..k1.features.len() {
        if k1.map_points()[i].is_some() {
            continue;
        }
        let Some(s) = k1.features.stereo[i] else {
            continue;
        };
        let kp = &k1.features.keypoints[i];
        let uv = Vec2::new(f64::from(kp.x), f64::from(kp.y));
        let p_w = T_w_c1.transform_point(&rig.left.unproject(&uv, s.depth));
        let Some(uv2) = rig.left.project(&k2.T_c_w.transform_point(&p_w)) else {
            continue;
        };
        let radius = SEARCH_WINDOW * map.pyramid.scale(u32::from(kp.octave));
        let Some(d1) = k1.features.descriptors.row(i) else {
            continue;
        };
        let (mut best, mut second) = ((usize::MAX, f32::INFINITY), f32::INFINITY);
        for (j, k) in k2.features.keypoints.iter().enumerate() {
            if k2.map_points()[j].is_some()
                || (f64::from(k.x) - uv2.x).abs() > radius
                || (f64::from(k.y) - uv2.y).abs() > radius
            {
                continue;
            }
            let Some(d2) = k2.features.descriptors.row(j) else {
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
        if best.0 == usize::MAX || best.1 > thresholds.low || best.1 > RATIO * second {
            continue;
        }
        if best_for_2[best.0].is_none_or(|b| best.1 < b.0) {
            best_for_2[best.0] = Some((best.1, i));
        }
    }
    best_for_2
        .iter()
        .enumerate()
        .filter_map(|(j, b)| b.map(|(_, i)| (i, j)))
        .collect()
}

/// Linear triangulation of normalised image points `x1`, `x2` seen from `T_c1_w`, `T_c2_w`.
pub fn triangulate_dlt(T_c1_w: &Se3, x1: &Vec2, T_c2_w: &Se3, x2: &Vec2) -> Option<Vec3> {
    let p1: Matrix3x4<f64> = T_c1_w.to_matrix3x4();
    let p2: Matrix3x4<f64> = T_c2_w.to_matrix3x4();
    let mut a = Matrix4::zeros();
    for (r, (p, x)) in [(p1, x1), (p2, x2)].iter().enumerate() {
        a.set_row(2 * r, &(p.row(2) * x.x - p.row(0)));
        a.set_row(2 * r + 1, &(p.row(2) * x.y - p.row(1)));
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t?;
    let (i_min, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = v_t.row(i_min);
    if h[3].abs() < f64::EPSILON {
        return None;
    }
    let p = Vec3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]);
    p.iter().all(|v| v.is_finite()).then_some(p)
}

/// Cosine of the stereo parallax `cos(2 atan2(b/2, z))`.
fn cos_stereo_parallax(baseline: f64, depth: f64) -> f64 {
    (2.0 * (0.5 * baseline).atan2(depth)).cos()
}

/// Triangulates one match and checks it (see the module doc).
fn triangulate_pair(
    map: &Map,
    k1: &KeyFrame,
    i1: usize,
    k2: &KeyFrame,
    i2: usize,
    rig: &StereoRig,
) -> Option<Vec3> {
    let cam = &rig.left;
    let kp1 = &k1.features.keypoints[i1];
    let kp2 = &k2.features.keypoints[i2];
    let uv1 = Vec2::new(f64::from(kp1.x), f64::from(kp1.y));
    let uv2 = Vec2::new(f64::from(kp2.x), f64::from(kp2.y));
    let n1 = Vec2::new((uv1.x - cam.cx) / cam.fx, (uv1.y - cam.cy) / cam.fy);
    let n2 = Vec2::new((uv2.x - cam.cx) / cam.fx, (uv2.y - cam.cy) / cam.fy);
    let (T_w_c1, T_w_c2) = (k1.T_w_c(), k2.T_w_c());
    let ray1 = T_w_c1.rotate(&Vec3::new(n1.x, n1.y, 1.0));
    let ray2 = T_w_c2.rotate(&Vec3::new(n2.x, n2.y, 1.0));
    let cos_rays = ray1.dot(&ray2) / (ray1.norm() * ray2.norm());
    let (s1, s2) = (k1.features.stereo[i1], k2.features.stereo[i2]);
    let cos_s1 = s1.map_or(2.0, |s| cos_stereo_parallax(rig.baseline, s.depth));
    let cos_s2 = s2.map_or(2.0, |s| cos_stereo_parallax(rig.baseline, s.depth));
    let cos_stereo = cos_s1.min(cos_s2);
    let p_w = if cos_rays < cos_stereo && cos_rays > 0.0 {
        triangulate_dlt(&k1.T_c_w, &n1, &k2.T_c_w, &n2)?
    } else if s1.is_some() && cos_s1 <= cos_s2 {
        T_w_c1.transform_point(&cam.unproject(&uv1, s1?.depth))
    } else if let Some(s) = s2 {
        T_w_c2.transform_point(&cam.unproject(&uv2, s.depth))
    } else {
        return None;
    };
    for (k, kp, uv, st) in [(k1, kp1, uv1, s1), (k2, kp2, uv2, s2)] {
        let p_c = k.T_c_w.transform_point(&p_w);
        let proj = rig.project_stereo(&p_c)?;
        let inv_sigma2 = map.pyramid.inv_sigma2(u32::from(kp.octave));
        let e2 = (proj.x - uv.x).powi(2) + (proj.y - uv.y).powi(2);
        let ok = match st {
            Some(s) => (e2 + (proj.z - s.u_right).powi(2)) * inv_sigma2 <= CHI2_STEREO,
            None => e2 * inv_sigma2 <= CHI2_MONO,
        };
        if !ok {
            return None;
        }
    }
    let d1 = (p_w - k1.camera_center()).norm();
    let d2 = (p_w - k2.camera_center()).norm();
    if d1 <= 0.0 || d2 <= 0.0 {
        return None;
    }
    let ratio_dist = d2 / d1;
    let ratio_octave =
        map.pyramid.scale(u32::from(kp1.octave)) / map.pyramid.scale(u32::from(kp2.octave));
    let factor = RATIO_FACTOR_SLACK * map.pyramid.scale_factor;
    if ratio_dist * factor < ratio_octave || ratio_dist > ratio_octave * factor {
        return None;
    }
    Some(p_w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    #[test]
    fn dlt_recovers_a_point_from_two_views() {
        let T1 = Se3::identity();
        let T2 = Se3::exp(&Vector6::new(-1.0, 0.1, 0.2, 0.01, -0.05, 0.02));
        let p = Vec3::new(1.5, -0.5, 12.0);
        let norm = |T: &Se3| {
            let q = T.transform_point(&p);
            Vec2::new(q.x / q.z, q.y / q.z)
        };
        let got = triangulate_dlt(&T1, &norm(&T1), &T2, &norm(&T2)).unwrap();
        assert!((got - p).norm() < 1e-8, "{got:?}");
    }

    #[test]
    fn stereo_parallax_cosine() {
        // b = 0.54 m at 10 m: θ = 2 atan(0.27 / 10).
        let c = cos_stereo_parallax(0.54, 10.0);
        assert!((c - (2.0 * (0.027_f64).atan()).cos()).abs() < 1e-12);
    }
}
