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
//!
//! **Keypoints without a stereo match** (every keypoint in the monocular mode; in stereo only
//! with [`EPIPOLAR_IN_STEREO`], off) are matched by an **epipolar search** (ORB-SLAM2
//! `SearchForTriangulation`): with `T₂₁ = T_c2_w T_w_c1 = [R₂₁ | t₂₁]` the fundamental matrix
//! `F₂₁ = K⁻ᵀ [t₂₁]ₓ R₂₁ K⁻¹` maps the keypoint `x₁` to the epipolar line `l₂ = F₂₁ x₁` in
//! keyframe 2; the unmatched keypoints of 2 whose squared distance to it
//! `(l₂ᵀ x₂)² / (a² + b²)` is below `3.84 σ²` (χ² 1 dof, σ² of the octave of `x₂`), whose
//! octave is within one of `x₁`'s and which are not within `10 √s^l` px of the epipole
//! `e₂ = K T₂₁ (0,0,0)` (when neither keypoint has depth) are compared by descriptor; the
//! nearest (≤ `low`, ratio [`RATIO`] to the second) is the match, and each keypoint of 2 keeps
//! its best claimant. ORB-SLAM2 restricts candidates to the same bag-of-words node; we test
//! every unmatched keypoint of 2 against the line instead (no vocabulary is needed).
//! Two monocular rays need a parallax of more than `acos(0.9998)` ≈ 1.15° (ORB-SLAM2).
//!
//! **Neighbours** (ORB-SLAM2): 10 best covisibles for stereo, 20 for monocular; a stereo pair
//! closer than the baseline is skipped, a monocular one when `baseline / median scene depth of
//! keyframe 2 < 0.01` ([`MIN_BASELINE_DEPTH_RATIO`]).

use crate::map::{scene_median_depth, KeyFrame, KeyFrameId, Map, MapPointId};
use crate::matcher::{ratio_nearest, Claims, MatchThresholds};
use crate::optim::{CHI2_MONO, CHI2_STEREO};
use crate::Result;
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};
use ssp_geometry::{Se3, StereoRig, Vec2, Vec3};

/// Whether the stereo mode also triangulates keypoints without a stereo match by epipolar
/// search (ORB-SLAM2 does). Off: on the `tiny` sequence with sp-v1 it raised the ATE from
/// 0.044 m to 0.61 m (session 3, not yet understood: probably wrong matches along the line in
/// the repeated procedural textures, which ORB-SLAM2's bag-of-words nodes and rotation check
/// would reject); the monocular mode, which has no other source of points, always uses it.
const EPIPOLAR_IN_STEREO: bool = false;

/// Covisible keyframes searched (ORB-SLAM2 stereo: 10).
pub const NEIGHBOURS: usize = 10;
/// Covisible keyframes searched in the monocular mode (ORB-SLAM2: 20).
pub const NEIGHBOURS_MONO: usize = 20;
/// Monocular pairs need `baseline / median depth ≥ 0.01` (ORB-SLAM2 `CreateNewMapPoints`).
pub const MIN_BASELINE_DEPTH_RATIO: f64 = 0.01;
/// χ² (1 dof, 95 %) of the point-to-epipolar-line distance (ORB-SLAM2
/// `CheckDistEpipolarLine`: 3.84).
pub const CHI2_EPIPOLAR: f64 = 3.84;
/// Keypoints closer than `√(EPIPOLE_RADIUS2 · s^l)` to the epipole are skipped (ORB-SLAM2:
/// 100 · scale factor).
const EPIPOLE_RADIUS2: f64 = 100.0;
/// Two monocular rays need `cos(parallax)` below this (ORB-SLAM2: 0.9998).
pub const MAX_MONO_PARALLAX_COS: f64 = 0.9998;
/// Half size of the search window around the predicted position, in pixels at octave 0.
pub const SEARCH_WINDOW: f64 = 10.0;
/// Lowe ratio (ORB-SLAM2 `SearchForTriangulation`: 0.6).
pub const RATIO: f32 = 0.6;
/// Scale-consistency slack (ORB-SLAM2: 1.5 · scale factor).
const RATIO_FACTOR_SLACK: f64 = 1.5;

/// Creates the new points; returns their ids. `monocular`: no keyframe has stereo depth
/// (neighbours and baseline test of the monocular mode).
pub fn create_new_map_points(
    map: &mut Map,
    kf: KeyFrameId,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
    monocular: bool,
) -> Result<Vec<MapPointId>> {
    let n_neighbours = if monocular {
        NEIGHBOURS_MONO
    } else {
        NEIGHBOURS
    };
    let neighbours = map.keyframe(kf)?.best_covisibles(n_neighbours);
    let mut created = Vec::new();
    for n in neighbours {
        let (k1, k2) = (map.keyframe(kf)?, map.keyframe(n)?);
        let baseline = (k1.camera_center() - k2.camera_center()).norm();
        if monocular {
            let Some(depth) = scene_median_depth(map, k2) else {
                continue;
            };
            if baseline / depth < MIN_BASELINE_DEPTH_RATIO {
                continue;
            }
        } else if baseline < rig.baseline {
            continue;
        }
        let mut matches = search_pairs(map, k1, k2, rig, thresholds);
        if monocular || EPIPOLAR_IN_STEREO {
            let taken: std::collections::BTreeSet<usize> = matches.iter().map(|m| m.1).collect();
            matches.extend(
                search_epipolar(map, k1, k2, rig, thresholds)
                    .into_iter()
                    .filter(|m| !taken.contains(&m.1)),
            );
        }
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
    let mut claims = Claims::new(k2.features.len());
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
        let candidates = k2
            .features
            .keypoints
            .iter()
            .enumerate()
            .filter_map(|(j, k)| {
                (k2.map_points()[j].is_none()
                    && (f64::from(k.x) - uv2.x).abs() <= radius
                    && (f64::from(k.y) - uv2.y).abs() <= radius)
                    .then_some(j)
            });
        let table = &k2.features.descriptors;
        if let Some(m) = ratio_nearest(&d1, table, candidates, thresholds.low, RATIO) {
            claims.offer(i, m);
        }
    }
    claims.pairs()
}

/// The fundamental matrix `F₂₁` (`x₂ᵀ F₂₁ x₁ = 0` in pixels) between two keyframes of one
/// camera `K`: `K⁻ᵀ [t₂₁]ₓ R₂₁ K⁻¹` with `T₂₁ = T_c2_w T_w_c1`.
pub fn fundamental_between(k: &Matrix3<f64>, T_c1_w: &Se3, T_c2_w: &Se3) -> Option<Matrix3<f64>> {
    let T21 = T_c2_w.compose(&T_c1_w.inverse());
    let t = T21.translation;
    let tx = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
    let k_inv = k.try_inverse()?;
    Some(k_inv.transpose() * tx * T21.rotation * k_inv)
}

/// Epipolar-search matches `(i1, i2)` of the keypoints of `k1` without a map point and
/// without stereo depth with unmatched keypoints of `k2` (see the module doc).
fn search_epipolar(
    map: &Map,
    k1: &KeyFrame,
    k2: &KeyFrame,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
) -> Vec<(usize, usize)> {
    let cam = &rig.left;
    let k = Matrix3::new(cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0);
    let Some(f21) = fundamental_between(&k, &k1.T_c_w, &k2.T_c_w) else {
        return Vec::new();
    };
    // Epipole: the centre of camera 1 seen from camera 2 (none when it is behind).
    let epipole = cam.project(&k2.T_c_w.transform_point(&k1.camera_center()));
    let free2: Vec<usize> = (0..k2.features.len())
        .filter(|&j| k2.map_points()[j].is_none())
        .collect();
    let mut claims = Claims::new(k2.features.len());
    for i in 0..k1.features.len() {
        if k1.map_points()[i].is_some() || k1.features.stereo[i].is_some() {
            continue;
        }
        let kp1 = &k1.features.keypoints[i];
        let Some(d1) = k1.features.descriptors.row(i) else {
            continue;
        };
        let l = f21 * Vector3::new(f64::from(kp1.x), f64::from(kp1.y), 1.0);
        let den = l.x * l.x + l.y * l.y;
        if !(den > 0.0 && den.is_finite()) {
            continue;
        }
        let candidates = free2.iter().copied().filter(|&j| {
            let kp2 = &k2.features.keypoints[j];
            if (i32::from(kp2.octave) - i32::from(kp1.octave)).abs() > 1 {
                return false;
            }
            let (u2, v2) = (f64::from(kp2.x), f64::from(kp2.y));
            let level2 = u32::from(kp2.octave);
            let num = l.x * u2 + l.y * v2 + l.z;
            if num * num / den >= CHI2_EPIPOLAR * map.pyramid.scale(level2).powi(2) {
                return false;
            }
            if k2.features.stereo[j].is_none() {
                if let Some(e) = epipole {
                    let (ex, ey) = (e.x - u2, e.y - v2);
                    if ex * ex + ey * ey < EPIPOLE_RADIUS2 * map.pyramid.scale(level2) {
                        return false;
                    }
                }
            }
            true
        });
        let table = &k2.features.descriptors;
        if let Some(m) = ratio_nearest(&d1, table, candidates, thresholds.low, RATIO) {
            claims.offer(i, m);
        }
    }
    claims.pairs()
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
    let mono_pair = s1.is_none() && s2.is_none();
    if mono_pair && cos_rays >= MAX_MONO_PARALLAX_COS {
        return None;
    }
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
