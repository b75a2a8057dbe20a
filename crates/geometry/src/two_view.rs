//! Two-view initialisation of monocular SLAM, as ORB-SLAM2's `Initializer` (Mur-Artal, Montiel
//! & Tardós, "ORB-SLAM", T-RO 2015, section IV).
//!
//! From pixel matches `x₁ᵢ ↔ x₂ᵢ` of one camera K:
//! 1. **Models.** A homography `x₂ ~ H₂₁ x₁` (normalised DLT, ≥ 4 points) and a fundamental
//!    matrix `x₂ᵀ F₂₁ x₁ = 0` (Hartley's normalised 8-point algorithm: isotropic normalisation,
//!    the null vector of AᵀA, rank 2 enforced by zeroing the smallest singular value).
//! 2. **RANSAC.** 200 iterations on the *same* random sets of 8 matches for both models. Each
//!    model is scored with ORB-SLAM2's symmetric transfer score: for H, in each image,
//!    `χ² = ‖x − Hx'‖²/σ²` and a match adds `5.991 − χ²` when `χ² < 5.991` (χ² 2 dof, 95 %);
//!    for F, the squared distance to the epipolar line, `χ² = (lᵀx)²/(l₁²+l₂²)/σ²`, rejected above
//!    3.841 (χ² 1 dof, 95 %) but scored as `5.991 − χ²` so both models live on one scale.
//!    A match is an inlier if it passes in both images.
//! 3. **Selection.** `R_H = S_H / (S_H + S_F)`; the homography is chosen when `R_H > 0.40`.
//! 4. **Reconstruction.** From F: `E = Kᵀ F K = U diag(1,1,0) Vᵀ`, four solutions
//!    `(U W Vᵀ or U Wᵀ Vᵀ, ±u₃)`. From H: Faugeras & Lustman's decomposition of
//!    `A = K⁻¹ H K = U diag(d₁,d₂,d₃) Vᵀ` (d' = ±d₂, four sign choices each: eight solutions).
//!    Each solution triangulates the inliers (linear DLT) and counts the *good* points: finite,
//!    in front of both cameras (or at near-zero parallax), reprojection error² below `4σ²` in
//!    both images. The parallax of a solution is the angle at the 51st smallest parallax
//!    (ORB-SLAM2 takes `min(50, n−1)` of the sorted cosines). F is accepted when exactly one
//!    solution has more than 70 % of the best count, that count is ≥ max(0.9·inliers, 50) and
//!    parallax ≥ 1°; H when the best has ≥ 50 good points, > 0.9·inliers, parallax ≥ 1° and the
//!    second best has < 0.75 of its count.
//!
//! Unlike ORB-SLAM2, the best RANSAC model of each kind is refitted on all its inliers and the
//! refit kept when it scores higher.
//! Two more deviations in `reconstruct_from_homography` (issue 8): a second-best solution that
//! is the same motion as the best (within 0.01 rad in rotation and translation direction: the
//! decomposition's twin when the translation is parallel to the plane normal) is not counted as
//! an ambiguity; and a real two-fold ambiguity on the plane's points is broken by all matches
//! (the H outliers off the plane) when one solution then has fewer than 0.75 of the other's
//! good points.
//!
//! Status: tested on synthetic scenes (general → F, planar → H, pure rotation refused) and on
//! the real KITTI raw drive 0001 layout (LiDAR points projected through the ground-truth
//! motion: 1 of 6 frame pairs accepted, within 0.03 rad; the road-dominated rest refused as
//! ambiguous). Not yet run on real image matches (the ScanNet pairs need the features crate).
//!
//! The first camera is the world frame: the result is `T_c2_c1` with unit-norm translation
//! (monocular scale is arbitrary) and the points in frame 1.

use crate::homography::homography_dlt;
use crate::triangulation::{triangulate_linear, View};
use crate::{GeometryError, Mat3, PinholeCamera, Result, Se3, Vec2, Vec3};
use nalgebra::{SMatrix, SVector, Vector3};
use rand::Rng;

/// χ² at 95 % for 1 degree of freedom (point–line distance of F).
pub const CHI2_1DOF_95: f64 = 3.841;
/// χ² at 95 % for 2 degrees of freedom (transfer error of H; also the score offset of F).
pub const CHI2_2DOF_95: f64 = 5.991;
/// Cosine above which a point is considered to have no parallax (ORB-SLAM2 `CheckRT`).
const NO_PARALLAX_COS: f64 = 0.99998;
/// Index of the parallax used for a solution (ORB-SLAM2: the 50th of the sorted cosines).
const PARALLAX_RANK: usize = 50;
/// ORB-SLAM2's `ReconstructF`: solutions with more than 70 % of the best count are "similar".
const SIMILAR_SOLUTION_RATIO: f64 = 0.7;
/// ORB-SLAM2's `ReconstructH`: the second best must have fewer than 75 % of the best count.
const SECOND_BEST_RATIO: f64 = 0.75;
/// Singular values closer than this ratio make the homography decomposition degenerate.
const SINGULAR_RATIO_TOL: f64 = 1.00001;

/// Parameters of [`initialize`]. Defaults: ORB-SLAM2's monocular initialiser.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoViewParams {
    /// Standard deviation of the keypoint position (pixels, 1.0).
    pub sigma: f64,
    /// RANSAC iterations (200).
    pub iterations: usize,
    /// Homography chosen when `S_H / (S_H + S_F)` exceeds this (0.40).
    pub homography_ratio: f64,
    /// Minimum parallax of the reconstruction in degrees (1.0).
    pub min_parallax_deg: f64,
    /// Minimum number of triangulated points (50).
    pub min_triangulated: usize,
    /// Fraction of the inliers that must be good points (0.9).
    pub min_good_ratio: f64,
}

impl Default for TwoViewParams {
    fn default() -> Self {
        Self {
            sigma: 1.0,
            iterations: 200,
            homography_ratio: 0.40,
            min_parallax_deg: 1.0,
            min_triangulated: 50,
            min_good_ratio: 0.9,
        }
    }
}

/// Which model explained the scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TwoViewModel {
    /// Planar scene or low parallax: homography.
    Homography,
    /// General scene: fundamental matrix.
    Fundamental,
}

/// A model found by RANSAC with its score and inliers.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoredModel {
    /// `H₂₁` or `F₂₁`.
    pub matrix: Mat3,
    /// ORB-SLAM2 score (larger is better).
    pub score: f64,
    /// Inlier flag per match.
    pub inliers: Vec<bool>,
}

/// A successful two-view reconstruction.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoViewResult {
    /// The chosen model.
    pub model: TwoViewModel,
    /// Pose of camera 1 in camera 2 (`p_c2 = T_c2_c1 p_c1`), translation of unit norm.
    pub T_c2_c1: Se3,
    /// Triangulated point (frame 1) per match, `None` when not triangulated.
    pub points_c1: Vec<Option<Vec3>>,
    /// Number of triangulated points.
    pub n_triangulated: usize,
    /// Parallax of the reconstruction in degrees.
    pub parallax_deg: f64,
    /// Homography score.
    pub score_h: f64,
    /// Fundamental score.
    pub score_f: f64,
}

/// Isotropic normalisation (Hartley): centroid to the origin, mean distance √2.
fn normalisation(points: &[Vec2]) -> Result<Mat3> {
    let n = points.len() as f64;
    let c = points.iter().fold(Vec2::zeros(), |a, p| a + p) / n;
    let mean = points.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
    if mean <= f64::EPSILON {
        return Err(GeometryError::Degenerate("all points coincide".into()));
    }
    let s = std::f64::consts::SQRT_2 / mean;
    Ok(Mat3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0))
}

fn check_matches(uv1: &[Vec2], uv2: &[Vec2], needed: usize) -> Result<()> {
    if uv1.len() != uv2.len() {
        return Err(GeometryError::LengthMismatch {
            what: "two-view matches",
            a: uv1.len(),
            b: uv2.len(),
        });
    }
    if uv1.len() < needed {
        return Err(GeometryError::TooFew {
            what: "two-view matches",
            needed,
            got: uv1.len(),
        });
    }
    if !uv1
        .iter()
        .chain(uv2)
        .all(|p| p.iter().all(|v| v.is_finite()))
    {
        return Err(GeometryError::NonFinite("two-view matches"));
    }
    Ok(())
}

/// Normalised 8-point fundamental matrix with `x₂ᵀ F x₁ = 0` (≥ 8 matches, least squares).
pub fn fundamental_8point(uv1: &[Vec2], uv2: &[Vec2]) -> Result<Mat3> {
    check_matches(uv1, uv2, 8)?;
    let t1 = normalisation(uv1)?;
    let t2 = normalisation(uv2)?;
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (a, b) in uv1.iter().zip(uv2) {
        let p = t1 * Vector3::new(a.x, a.y, 1.0);
        let q = t2 * Vector3::new(b.x, b.y, 1.0);
        let row = SVector::<f64, 9>::from_column_slice(&[
            q.x * p.x,
            q.x * p.y,
            q.x,
            q.y * p.x,
            q.y * p.y,
            q.y,
            p.x,
            p.y,
            1.0,
        ]);
        ata += row * row.transpose();
    }
    let eig = ata.symmetric_eigen();
    let imin = (0..9)
        .min_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]))
        .unwrap_or(0);
    let f = eig.eigenvectors.column(imin);
    let fn_ = Mat3::new(f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]);
    // Rank 2.
    let svd = fn_.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(GeometryError::Degenerate(
            "SVD failed in the 8-point algorithm".into(),
        ));
    };
    let mut s = svd.singular_values;
    let imin = (0..3).min_by(|&i, &j| s[i].total_cmp(&s[j])).unwrap_or(2);
    s[imin] = 0.0;
    let f2 = u * Mat3::from_diagonal(&s) * v_t;
    let f = t2.transpose() * f2 * t1;
    let norm = f.norm();
    if !(norm > 0.0 && norm.is_finite()) {
        return Err(GeometryError::Degenerate(
            "fundamental matrix vanished".into(),
        ));
    }
    Ok(f / norm)
}

fn transfer(h: &Mat3, p: &Vec2) -> Option<Vec2> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    (q.z.abs() > f64::EPSILON).then(|| Vec2::new(q.x / q.z, q.y / q.z))
}

/// ORB-SLAM2's `CheckHomography` score and inliers of `H₂₁`.
pub fn score_homography(h21: &Mat3, uv1: &[Vec2], uv2: &[Vec2], sigma: f64) -> (f64, Vec<bool>) {
    let inv_s2 = 1.0 / (sigma * sigma);
    let h12 = h21.try_inverse();
    let mut score = 0.0;
    let mut inliers = vec![false; uv1.len()];
    for (i, (a, b)) in uv1.iter().zip(uv2).enumerate() {
        let mut good = true;
        // In image 2: x₂ vs H₂₁ x₁; in image 1: x₁ vs H₁₂ x₂.
        for (m, src, dst) in [(Some(*h21), a, b), (h12, b, a)] {
            let chi = m
                .and_then(|m| transfer(&m, src))
                .map(|q| (q - dst).norm_squared() * inv_s2)
                .unwrap_or(f64::INFINITY);
            if chi > CHI2_2DOF_95 {
                good = false;
            } else {
                score += CHI2_2DOF_95 - chi;
            }
        }
        inliers[i] = good;
    }
    (score, inliers)
}

/// ORB-SLAM2's `CheckFundamental` score and inliers of `F₂₁`.
pub fn score_fundamental(f21: &Mat3, uv1: &[Vec2], uv2: &[Vec2], sigma: f64) -> (f64, Vec<bool>) {
    let inv_s2 = 1.0 / (sigma * sigma);
    let mut score = 0.0;
    let mut inliers = vec![false; uv1.len()];
    for (i, (a, b)) in uv1.iter().zip(uv2).enumerate() {
        let x1 = Vector3::new(a.x, a.y, 1.0);
        let x2 = Vector3::new(b.x, b.y, 1.0);
        let mut good = true;
        // Line in image 2 is F x₁, in image 1 Fᵀ x₂.
        for (l, x) in [(f21 * x1, x2), (f21.transpose() * x2, x1)] {
            let den = l.x * l.x + l.y * l.y;
            let chi = if den > 0.0 {
                l.dot(&x).powi(2) / den * inv_s2
            } else {
                f64::INFINITY
            };
            if chi > CHI2_1DOF_95 {
                good = false;
            } else {
                score += CHI2_2DOF_95 - chi;
            }
        }
        inliers[i] = good;
    }
    (score, inliers)
}

/// RANSAC for H and F on the same random 8-point sets; returns `(H, F)` (each `None` if no
/// minimal set gave a model).
pub fn find_models<R: Rng>(
    uv1: &[Vec2],
    uv2: &[Vec2],
    params: &TwoViewParams,
    rng: &mut R,
) -> Result<(Option<ScoredModel>, Option<ScoredModel>)> {
    check_matches(uv1, uv2, 8)?;
    let n = uv1.len();
    let mut best_h: Option<ScoredModel> = None;
    let mut best_f: Option<ScoredModel> = None;
    for _ in 0..params.iterations {
        let idx = rand::seq::index::sample(rng, n, 8);
        let s1: Vec<Vec2> = idx.iter().map(|i| uv1[i]).collect();
        let s2: Vec<Vec2> = idx.iter().map(|i| uv2[i]).collect();
        if let Ok(h) = homography_dlt(&s1, &s2) {
            let (score, inliers) = score_homography(&h, uv1, uv2, params.sigma);
            if best_h.as_ref().is_none_or(|b| score > b.score) {
                best_h = Some(ScoredModel {
                    matrix: h,
                    score,
                    inliers,
                });
            }
        }
        if let Ok(f) = fundamental_8point(&s1, &s2) {
            let (score, inliers) = score_fundamental(&f, uv1, uv2, params.sigma);
            if best_f.as_ref().is_none_or(|b| score > b.score) {
                best_f = Some(ScoredModel {
                    matrix: f,
                    score,
                    inliers,
                });
            }
        }
    }
    // Refit each model on all its inliers and keep the refit when it scores higher (a small
    // addition to ORB-SLAM2, which keeps the minimal-set model).
    if let Some(m) = best_h.as_mut() {
        let (a, b) = select(uv1, uv2, &m.inliers);
        if let Ok(h) = homography_dlt(&a, &b) {
            let (score, inliers) = score_homography(&h, uv1, uv2, params.sigma);
            if score > m.score {
                *m = ScoredModel {
                    matrix: h,
                    score,
                    inliers,
                };
            }
        }
    }
    if let Some(m) = best_f.as_mut() {
        let (a, b) = select(uv1, uv2, &m.inliers);
        if let Ok(f) = fundamental_8point(&a, &b) {
            let (score, inliers) = score_fundamental(&f, uv1, uv2, params.sigma);
            if score > m.score {
                *m = ScoredModel {
                    matrix: f,
                    score,
                    inliers,
                };
            }
        }
    }
    Ok((best_h, best_f))
}

fn select(uv1: &[Vec2], uv2: &[Vec2], inliers: &[bool]) -> (Vec<Vec2>, Vec<Vec2>) {
    (0..uv1.len())
        .filter(|&i| inliers[i])
        .map(|i| (uv1[i], uv2[i]))
        .unzip()
}

/// Result of checking one (R, t) hypothesis.
#[derive(Clone)]
struct Check {
    n_good: usize,
    parallax_deg: f64,
    points: Vec<Option<Vec3>>,
}

/// ORB-SLAM2's `CheckRT`: triangulate the inliers and count the good points.
fn check_rt(
    camera: &PinholeCamera,
    T_c2_c1: &Se3,
    uv1: &[Vec2],
    uv2: &[Vec2],
    inliers: &[bool],
    th2: f64,
) -> Check {
    let o2 = -(T_c2_c1.rotation.transpose() * T_c2_c1.translation);
    let mut cos_par = Vec::new();
    let mut points = vec![None; uv1.len()];
    let mut n_good = 0;
    for i in 0..uv1.len() {
        if !inliers[i] {
            continue;
        }
        let v1 = View {
            camera,
            T_c_w: Se3::identity(),
            uv: uv1[i],
        };
        let v2 = View {
            camera,
            T_c_w: *T_c2_c1,
            uv: uv2[i],
        };
        let Ok(p) = triangulate_linear(&v1, &v2) else {
            continue;
        };
        let n1 = p;
        let n2 = p - o2;
        let cos = n1.dot(&n2) / (n1.norm() * n2.norm());
        if !cos.is_finite() {
            continue;
        }
        if p.z <= 0.0 && cos < NO_PARALLAX_COS {
            continue;
        }
        let p2 = T_c2_c1.transform_point(&p);
        if p2.z <= 0.0 && cos < NO_PARALLAX_COS {
            continue;
        }
        let e1 = camera.project(&p).map(|q| (q - uv1[i]).norm_squared());
        let e2 = camera.project(&p2).map(|q| (q - uv2[i]).norm_squared());
        match (e1, e2) {
            (Some(a), Some(b)) if a <= th2 && b <= th2 => {}
            _ => continue,
        }
        cos_par.push(cos);
        n_good += 1;
        if cos < NO_PARALLAX_COS {
            points[i] = Some(p);
        }
    }
    let parallax_deg = if cos_par.is_empty() {
        0.0
    } else {
        cos_par.sort_by(f64::total_cmp);
        let k = PARALLAX_RANK.min(cos_par.len() - 1);
        cos_par[k].clamp(-1.0, 1.0).acos().to_degrees()
    };
    Check {
        n_good,
        parallax_deg,
        points,
    }
}

/// 3x3 SVD with singular values sorted in decreasing order (nalgebra does not sort).
fn sorted_svd(m: &Mat3) -> Result<(Mat3, Vec3, Mat3)> {
    let svd = m.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(GeometryError::Degenerate("SVD failed".into()));
    };
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| svd.singular_values[j].total_cmp(&svd.singular_values[i]));
    let u_s = Mat3::from_columns(&[u.column(order[0]), u.column(order[1]), u.column(order[2])]);
    let v_s = Mat3::from_rows(&[v_t.row(order[0]), v_t.row(order[1]), v_t.row(order[2])]);
    let s = Vec3::new(
        svd.singular_values[order[0]],
        svd.singular_values[order[1]],
        svd.singular_values[order[2]],
    );
    Ok((u_s, s, v_s))
}

fn count_inliers(inliers: &[bool]) -> usize {
    inliers.iter().filter(|&&b| b).count()
}

/// The four (R, t) of an essential matrix `E₂₁` (ORB-SLAM2 `DecomposeE`).
pub fn decompose_essential(e21: &Mat3) -> Result<[Se3; 4]> {
    let (u, _, v_t) = sorted_svd(e21)?;
    let t = u.column(2).into_owned();
    let t = t / t.norm();
    let w = Mat3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let fix = |r: Mat3| if r.determinant() < 0.0 { -r } else { r };
    let r1 = fix(u * w * v_t);
    let r2 = fix(u * w.transpose() * v_t);
    Ok([
        Se3::new(r1, t),
        Se3::new(r1, -t),
        Se3::new(r2, t),
        Se3::new(r2, -t),
    ])
}

/// Reconstruction from `F₂₁` (ORB-SLAM2 `ReconstructF`).
pub fn reconstruct_from_fundamental(
    camera: &PinholeCamera,
    f21: &Mat3,
    uv1: &[Vec2],
    uv2: &[Vec2],
    inliers: &[bool],
    params: &TwoViewParams,
) -> Result<(Se3, Vec<Option<Vec3>>, f64)> {
    let k = camera.k();
    let e21 = k.transpose() * f21 * k;
    let th2 = 4.0 * params.sigma * params.sigma;
    let checks: Vec<(Se3, Check)> = decompose_essential(&e21)?
        .into_iter()
        .map(|t| {
            let c = check_rt(camera, &t, uv1, uv2, inliers, th2);
            (t, c)
        })
        .collect();
    let n = count_inliers(inliers);
    let max_good = checks.iter().map(|(_, c)| c.n_good).max().unwrap_or(0);
    let min_good =
        ((params.min_good_ratio * n as f64).round() as usize).max(params.min_triangulated);
    let similar = checks
        .iter()
        .filter(|(_, c)| c.n_good as f64 > SIMILAR_SOLUTION_RATIO * max_good as f64)
        .count();
    if max_good < min_good {
        return Err(GeometryError::Degenerate(format!(
            "F reconstruction: {max_good} good points, need {min_good} (of {n} inliers)"
        )));
    }
    if similar > 1 {
        return Err(GeometryError::Degenerate(format!(
            "F reconstruction: {similar} ambiguous solutions (low parallax)"
        )));
    }
    let Some((pose, check)) = checks.into_iter().find(|(_, c)| c.n_good == max_good) else {
        return Err(GeometryError::Degenerate(
            "F reconstruction: no solution".into(),
        ));
    };
    if check.parallax_deg < params.min_parallax_deg {
        return Err(GeometryError::Degenerate(format!(
            "F reconstruction: parallax {:.3}° below {}°",
            check.parallax_deg, params.min_parallax_deg
        )));
    }
    Ok((pose, check.points, check.parallax_deg))
}

/// The eight motion hypotheses of a calibrated homography `A = K⁻¹ H₂₁ K` (Faugeras & Lustman
/// 1988, as ORB-SLAM2 `ReconstructH`): `(T_c2_c1, plane normal in frame 1)`.
pub fn decompose_homography(camera: &PinholeCamera, h21: &Mat3) -> Result<Vec<(Se3, Vec3)>> {
    let k = camera.k();
    let k_inv = k
        .try_inverse()
        .ok_or_else(|| GeometryError::Degenerate("camera matrix not invertible".into()))?;
    let a = k_inv * h21 * k;
    let (u, d, v_t) = sorted_svd(&a)?;
    let v = v_t.transpose();
    let s = u.determinant() * v_t.determinant();
    let (d1, d2, d3) = (d[0], d[1], d[2]);
    if d1 / d2 < SINGULAR_RATIO_TOL || d2 / d3 < SINGULAR_RATIO_TOL {
        return Err(GeometryError::Degenerate(
            "homography decomposition: repeated singular values (pure rotation?)".into(),
        ));
    }
    let aux1 = ((d1 * d1 - d2 * d2) / (d1 * d1 - d3 * d3)).sqrt();
    let aux3 = ((d2 * d2 - d3 * d3) / (d1 * d1 - d3 * d3)).sqrt();
    let x1 = [aux1, aux1, -aux1, -aux1];
    let x3 = [aux3, -aux3, aux3, -aux3];
    let root = ((d1 * d1 - d2 * d2) * (d2 * d2 - d3 * d3)).sqrt();
    let mut out = Vec::with_capacity(8);
    // d' = +d₂.
    let st = root / ((d1 + d3) * d2);
    let ct = (d2 * d2 + d1 * d3) / ((d1 + d3) * d2);
    let stheta = [st, -st, -st, st];
    for i in 0..4 {
        let rp = Mat3::new(ct, 0.0, -stheta[i], 0.0, 1.0, 0.0, stheta[i], 0.0, ct);
        let r = u * rp * v_t * s;
        let tp = Vec3::new(x1[i], 0.0, -x3[i]) * (d1 - d3);
        let t = u * tp;
        let mut n = v * Vec3::new(x1[i], 0.0, x3[i]);
        if n.z < 0.0 {
            n = -n;
        }
        out.push((Se3::new(r, t / t.norm()), n));
    }
    // d' = −d₂.
    let sp = root / ((d1 - d3) * d2);
    let cp = (d1 * d3 - d2 * d2) / ((d1 - d3) * d2);
    let sphi = [sp, -sp, -sp, sp];
    for i in 0..4 {
        let rp = Mat3::new(cp, 0.0, sphi[i], 0.0, -1.0, 0.0, sphi[i], 0.0, -cp);
        let r = u * rp * v_t * s;
        let tp = Vec3::new(x1[i], 0.0, x3[i]) * (d1 + d3);
        let t = u * tp;
        let mut n = v * Vec3::new(x1[i], 0.0, x3[i]);
        if n.z < 0.0 {
            n = -n;
        }
        out.push((Se3::new(r, t / t.norm()), n));
    }
    Ok(out)
}

/// Two motions closer than this rotation angle (rad) and translation direction angle (rad)
/// are the same solution of the homography decomposition.
const SAME_MOTION_TOL: f64 = 1e-2;

/// Whether two unit-translation motions agree within [`SAME_MOTION_TOL`].
fn same_motion(a: &Se3, b: &Se3) -> bool {
    let cos_r = (((a.rotation.transpose() * b.rotation).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let (ta, tb) = (a.translation, b.translation);
    let (na, nb) = (ta.norm(), tb.norm());
    if !(na > 0.0 && nb > 0.0) {
        return false;
    }
    let cos_t = (ta.dot(&tb) / (na * nb)).clamp(-1.0, 1.0);
    cos_r.acos() < SAME_MOTION_TOL && cos_t.acos() < SAME_MOTION_TOL
}

/// Reconstruction from `H₂₁` (ORB-SLAM2 `ReconstructH`).
pub fn reconstruct_from_homography(
    camera: &PinholeCamera,
    h21: &Mat3,
    uv1: &[Vec2],
    uv2: &[Vec2],
    inliers: &[bool],
    params: &TwoViewParams,
) -> Result<(Se3, Vec<Option<Vec3>>, f64)> {
    let th2 = 4.0 * params.sigma * params.sigma;
    let n = count_inliers(inliers);
    let mut checked: Vec<(Se3, Check)> = decompose_homography(camera, h21)?
        .into_iter()
        .map(|(pose, _)| {
            let c = check_rt(camera, &pose, uv1, uv2, inliers, th2);
            (pose, c)
        })
        .collect();
    // Best first (stable: the first of equal counts stays first).
    checked.sort_by_key(|c| std::cmp::Reverse(c.1.n_good));
    let Some((best_pose, best_check)) = checked.first().cloned() else {
        return Err(GeometryError::Degenerate(
            "H reconstruction: no solution".into(),
        ));
    };
    // The twin solution of the decomposition coincides with the true one when the translation
    // is parallel to the plane normal (e.g. driving towards a far wall): such a copy of the best
    // motion is not an ambiguity (a deviation from ORB-SLAM2, which rejects it).
    let second = checked
        .iter()
        .skip(1)
        .filter(|(p, _)| !same_motion(p, &best_pose))
        .max_by_key(|(_, c)| c.n_good)
        .cloned();
    let second_good = second.as_ref().map_or(0, |(_, c)| c.n_good);
    let (pose, check) = if (second_good as f64) >= SECOND_BEST_RATIO * best_check.n_good as f64 {
        // Ambiguous on the plane's points (the two-fold ambiguity of a homography): the
        // matches off the plane (H outliers) decide when one solution puts clearly more of all
        // matches in front with a small reprojection error (a deviation from ORB-SLAM2, which
        // gives up here).
        let all = vec![true; uv1.len()];
        let a = check_rt(camera, &best_pose, uv1, uv2, &all, th2).n_good;
        let (second_pose, second_check) = second.ok_or_else(|| {
            GeometryError::Degenerate("H reconstruction: no second solution".into())
        })?;
        let b = check_rt(camera, &second_pose, uv1, uv2, &all, th2).n_good;
        if (b as f64) < SECOND_BEST_RATIO * a as f64 {
            (best_pose, best_check)
        } else if (a as f64) < SECOND_BEST_RATIO * b as f64 {
            (second_pose, second_check)
        } else {
            return Err(GeometryError::Degenerate(format!(
                "H reconstruction: ambiguous ({} vs {second_good} good points on the plane, {a} \
                 vs {b} of all matches)",
                best_check.n_good
            )));
        }
    } else {
        (best_pose, best_check)
    };
    let good = check.n_good;
    if good <= params.min_triangulated || (good as f64) <= params.min_good_ratio * n as f64 {
        return Err(GeometryError::Degenerate(format!(
            "H reconstruction: {good} good points of {n} inliers, need > {} and > {:.0} %",
            params.min_triangulated,
            params.min_good_ratio * 100.0
        )));
    }
    if check.parallax_deg < params.min_parallax_deg {
        return Err(GeometryError::Degenerate(format!(
            "H reconstruction: parallax {:.3}° below {}°",
            check.parallax_deg, params.min_parallax_deg
        )));
    }
    Ok((pose, check.points, check.parallax_deg))
}

/// Full ORB-SLAM2 monocular initialisation from matched pixels of two frames of one camera:
/// parallel H/F RANSAC, the model chosen by `R_H = S_H / (S_H + S_F)` against
/// `params.homography_ratio`, and that model's reconstruction only.
pub fn initialize<R: Rng>(
    camera: &PinholeCamera,
    uv1: &[Vec2],
    uv2: &[Vec2],
    params: &TwoViewParams,
    rng: &mut R,
) -> Result<TwoViewResult> {
    initialize_models(camera, uv1, uv2, params, rng, false)
}

/// [`initialize`] with one deviation from ORB-SLAM2: when the chosen model's reconstruction is
/// refused, the other model's is tried, and accepted only if it passes its own checks (single
/// clear solution, enough good points, parallax). Forward motion past facades often gives
/// `R_H > 0.40` with the two-fold homography ambiguity unresolved, where the fundamental matrix
/// reconstructs unambiguously. The error then names both refusals.
pub fn initialize_with_fallback<R: Rng>(
    camera: &PinholeCamera,
    uv1: &[Vec2],
    uv2: &[Vec2],
    params: &TwoViewParams,
    rng: &mut R,
) -> Result<TwoViewResult> {
    initialize_models(camera, uv1, uv2, params, rng, true)
}

/// [`initialize`] (`fallback = false`) and [`initialize_with_fallback`].
fn initialize_models<R: Rng>(
    camera: &PinholeCamera,
    uv1: &[Vec2],
    uv2: &[Vec2],
    params: &TwoViewParams,
    rng: &mut R,
    fallback: bool,
) -> Result<TwoViewResult> {
    let (h, f) = find_models(uv1, uv2, params, rng)?;
    let score_h = h.as_ref().map_or(0.0, |m| m.score);
    let score_f = f.as_ref().map_or(0.0, |m| m.score);
    if score_h + score_f <= 0.0 {
        return Err(GeometryError::Degenerate(
            "two-view: neither H nor F explains any match".into(),
        ));
    }
    let ratio = score_h / (score_h + score_f);
    let try_h = || {
        let m = h
            .as_ref()
            .ok_or_else(|| GeometryError::Degenerate("no homography".into()))?;
        reconstruct_from_homography(camera, &m.matrix, uv1, uv2, &m.inliers, params)
            .map(|r| (TwoViewModel::Homography, r))
    };
    let try_f = || {
        let m = f
            .as_ref()
            .ok_or_else(|| GeometryError::Degenerate("no fundamental matrix".into()))?;
        reconstruct_from_fundamental(camera, &m.matrix, uv1, uv2, &m.inliers, params)
            .map(|r| (TwoViewModel::Fundamental, r))
    };
    let homography_first = ratio > params.homography_ratio;
    let first = if homography_first { try_h() } else { try_f() };
    let chosen = match first {
        Err(e1) if fallback => {
            let second = if homography_first { try_f() } else { try_h() };
            second
                .map_err(|e2| GeometryError::Degenerate(format!("R_H {ratio:.2}: {e1}; then {e2}")))
        }
        other => other,
    };
    let (model, (T_c2_c1, points_c1, parallax_deg)) = chosen?;
    let n_triangulated = points_c1.iter().filter(|p| p.is_some()).count();
    Ok(TwoViewResult {
        model,
        T_c2_c1,
        points_c1,
        n_triangulated,
        parallax_deg,
        score_h,
        score_f,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap()
    }

    /// Matches of `n` points seen from identity and from `T_c2_c1`, with pixel noise and a
    /// fraction of outliers. `planar`: all points on the plane z = 8 in frame 1.
    fn scene(
        rng: &mut ChaCha8Rng,
        T_c2_c1: &Se3,
        n: usize,
        planar: bool,
        noise: f64,
        outliers: f64,
    ) -> (Vec<Vec2>, Vec<Vec2>, Vec<Vec3>, Vec<bool>) {
        let cam = camera();
        let (mut a, mut b, mut p, mut out) = (vec![], vec![], vec![], vec![]);
        while a.len() < n {
            let (x, y) = (rng.random_range(-4.0..4.0), rng.random_range(-3.0..3.0));
            // Plane: a slanted wall z = 8 + PLANE_SLOPE x (frame 1).
            let z = if planar {
                8.0 + PLANE_SLOPE * x
            } else {
                rng.random_range(4.0..12.0)
            };
            let p1 = Vec3::new(x, y, z);
            let (Some(q1), Some(q2)) =
                (cam.project(&p1), cam.project(&T_c2_c1.transform_point(&p1)))
            else {
                continue;
            };
            if !cam.contains(&q1, 0.0) || !cam.contains(&q2, 0.0) {
                continue;
            }
            let e = |rng: &mut ChaCha8Rng| {
                Vec2::new(
                    rng.random_range(-noise..=noise),
                    rng.random_range(-noise..=noise),
                )
            };
            let is_out = rng.random_bool(outliers);
            let q2 = if is_out {
                Vec2::new(rng.random_range(0.0..640.0), rng.random_range(0.0..480.0))
            } else {
                q2 + e(rng)
            };
            a.push(q1 + e(rng));
            b.push(q2);
            p.push(p1);
            out.push(is_out);
        }
        (a, b, p, out)
    }

    const PLANE_SLOPE: f64 = 0.3;

    fn motion() -> Se3 {
        // Sideways motion of 1 m with a small rotation: good parallax at 4–12 m.
        Se3::exp(&Vector6::new(-1.0, 0.1, 0.2, 0.02, -0.05, 0.01))
    }

    fn direction_error(est: &Se3, gt: &Se3) -> (f64, f64) {
        let r = crate::so3::angle(&(est.rotation * gt.rotation.transpose()));
        let c = est
            .translation
            .dot(&gt.translation.normalize())
            .clamp(-1.0, 1.0);
        (r, c.acos())
    }

    #[test]
    fn eight_point_satisfies_the_epipolar_constraint() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let gt = motion();
        let (a, b, _, _) = scene(&mut rng, &gt, 30, false, 0.0, 0.0);
        let f = fundamental_8point(&a, &b).unwrap();
        for (p, q) in a.iter().zip(&b) {
            let r = Vector3::new(q.x, q.y, 1.0).dot(&(f * Vector3::new(p.x, p.y, 1.0)));
            assert!(r.abs() < 1e-9, "residual {r}");
        }
        // Rank 2.
        assert!(f.determinant().abs() < 1e-12);
        // E = Kᵀ F K is proportional to [t]ₓ R.
        let k = camera().k();
        let e = k.transpose() * f * k;
        let e_gt = crate::so3::hat(&gt.translation) * gt.rotation;
        let (e, e_gt) = (e / e.norm(), e_gt / e_gt.norm());
        assert!((e - e_gt).norm().min((e + e_gt).norm()) < 1e-8);
    }

    #[test]
    fn general_scene_selects_f_and_recovers_the_motion() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let gt = motion();
        let (a, b, p, out) = scene(&mut rng, &gt, 300, false, 0.5, 0.2);
        let res = initialize(&camera(), &a, &b, &TwoViewParams::default(), &mut rng).unwrap();
        assert_eq!(res.model, TwoViewModel::Fundamental);
        assert!(res.score_h / (res.score_h + res.score_f) < 0.40);
        let (r, t) = direction_error(&res.T_c2_c1, &gt);
        assert!(
            r < 5e-3 && t < 2e-2,
            "rot {r} rad, translation direction {t} rad"
        );
        assert!(res.n_triangulated >= 200, "{}", res.n_triangulated);
        // Points up to the monocular scale (|t| = 1 vs ground truth |t|).
        let scale = gt.translation.norm();
        let mut errs: Vec<f64> = (0..a.len())
            .filter(|&i| !out[i])
            .filter_map(|i| res.points_c1[i].map(|q| (q * scale - p[i]).norm() / p[i].norm()))
            .collect();
        errs.sort_by(f64::total_cmp);
        assert!(
            errs[errs.len() / 2] < 0.02,
            "median relative point error {}",
            errs[errs.len() / 2]
        );
        // No outlier is triangulated.
        assert!((0..a.len())
            .filter(|&i| out[i])
            .all(|i| res.points_c1[i].is_none()));
    }

    #[test]
    fn planar_scene_selects_h_and_recovers_the_motion() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        // A sideways motion: with it the two physically valid homography solutions differ in
        // which points they put behind a camera, so ORB-SLAM2's 0.75 test can tell them apart.
        let gt = Se3::exp(&Vector6::new(-1.0, 0.05, 0.0, 0.0, -0.03, 0.0));
        let (a, b, _, _) = scene(&mut rng, &gt, 300, true, 0.5, 0.1);
        let res = initialize(&camera(), &a, &b, &TwoViewParams::default(), &mut rng).unwrap();
        assert_eq!(res.model, TwoViewModel::Homography);
        assert!(res.score_h / (res.score_h + res.score_f) > 0.40);
        let (r, t) = direction_error(&res.T_c2_c1, &gt);
        assert!(
            r < 1e-2 && t < 3e-2,
            "rot {r} rad, translation direction {t} rad"
        );
        assert!(res.n_triangulated >= 200);
    }

    #[test]
    fn homography_decomposition_contains_the_true_motion() {
        let gt = motion();
        // Plane n·p = d in frame 1 with n = (0,0,1), d = 8: H = K (R + t nᵀ/d) K⁻¹.
        let k = camera().k();
        let n = Vec3::new(0.0, 0.0, 1.0);
        let h = k * (gt.rotation + gt.translation * n.transpose() / 8.0) * k.try_inverse().unwrap();
        let sols = decompose_homography(&camera(), &h).unwrap();
        assert_eq!(sols.len(), 8);
        let best = sols
            .iter()
            .map(|(t, nn)| {
                let (r, d) = direction_error(t, &gt);
                r + d + (nn - n).norm()
            })
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-8, "{best}");
    }

    #[test]
    fn pure_rotation_and_bad_inputs_are_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let rot = Se3::exp(&Vector6::new(0.0, 0.0, 0.0, 0.02, 0.05, 0.0));
        let (a, b, _, _) = scene(&mut rng, &rot, 200, false, 0.3, 0.0);
        let err = initialize(&camera(), &a, &b, &TwoViewParams::default(), &mut rng).unwrap_err();
        assert!(matches!(err, GeometryError::Degenerate(_)), "{err}");
        let err = initialize(
            &camera(),
            &a[..7],
            &b[..7],
            &TwoViewParams::default(),
            &mut rng,
        )
        .unwrap_err();
        assert!(matches!(
            err,
            GeometryError::TooFew {
                needed: 8,
                got: 7,
                ..
            }
        ));
        let err = initialize(
            &camera(),
            &a[..9],
            &b[..8],
            &TwoViewParams::default(),
            &mut rng,
        )
        .unwrap_err();
        assert!(matches!(err, GeometryError::LengthMismatch { .. }));
        // Too few points for the 50-point minimum even if the geometry is good.
        let (a, b, _, _) = scene(&mut rng, &motion(), 40, false, 0.0, 0.0);
        let err = initialize(&camera(), &a, &b, &TwoViewParams::default(), &mut rng).unwrap_err();
        assert!(err.to_string().contains("good points"), "{err}");
    }
}

/// Real-data checks on the shared KITTI raw drive 0001 (416x128, real intrinsics, real LiDAR
/// structure, ground-truth motion). There are no image matches here: correspondences are the
/// LiDAR points of frame 0 projected into a later frame through the ground-truth pose, with pixel
/// noise and outliers, so the estimators run on a real scene layout and motion.
#[cfg(test)]
mod kitti_raw {
    use super::*;
    use crate::pnp::{pnp_ransac, PnpRansacParams};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::path::Path;

    const NPY_HEADER_LEN_OFFSET: usize = 8;
    /// Second frames paired with frame 0 (about 1.4 m of driving per frame).
    const FRAMES: [usize; 6] = [2, 3, 4, 5, 6, 8];
    /// An accepted initialisation may be off by ~1° in rotation here (0.5 px noise on a
    /// 416-pixel-wide image, road-dominated structure); bundle adjustment refines it later.
    const ACCEPTED_ROTATION_TOL: f64 = 0.03;

    fn read_matrix_rows(path: &Path) -> Vec<Vec<f64>> {
        std::fs::read_to_string(path)
            .unwrap()
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
            .collect()
    }

    /// float32 little-endian, C order, 128 x 416.
    fn read_depth(path: &Path) -> Vec<f32> {
        let b = std::fs::read(path).unwrap();
        assert_eq!(&b[..6], b"\x93NUMPY");
        let hl =
            u16::from_le_bytes([b[NPY_HEADER_LEN_OFFSET], b[NPY_HEADER_LEN_OFFSET + 1]]) as usize;
        let header = String::from_utf8_lossy(&b[10..10 + hl]).into_owned();
        assert!(
            header.contains("'<f4'") && header.contains("(128, 416)"),
            "{header}"
        );
        b[10 + hl..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }

    #[test]
    fn two_view_never_accepts_a_wrong_motion_and_pnp_recovers_the_real_kitti_pose() {
        let Some(dir) = ssp_testdata::shared("kitti/raw_2011_09_26_drive_0001_sync_02") else {
            return;
        };
        let k = read_matrix_rows(&dir.join("cam.txt"));
        let cam = PinholeCamera::new(k[0][0], k[1][1], k[0][2], k[1][2], 416, 128).unwrap();
        let poses = read_matrix_rows(&dir.join("poses.txt"));
        let pose = |i: usize| {
            let p = &poses[i];
            let r = Mat3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
            Se3::new(r, Vec3::new(p[3], p[7], p[11]))
        };
        let depth = read_depth(&dir.join("0000000000.npy"));
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let mut initialised = 0;
        for frame in FRAMES {
            let T_ck_c0 = pose(frame).inverse().compose(&pose(0));
            let (mut p0, mut uv0, mut uvk) = (vec![], vec![], vec![]);
            for (i, &z) in depth.iter().enumerate().step_by(7) {
                if z <= 0.0 {
                    continue;
                }
                let uv = Vec2::new((i % 416) as f64, (i / 416) as f64);
                let p = cam.unproject(&uv, z as f64);
                let Some(q) = cam.project(&T_ck_c0.transform_point(&p)) else {
                    continue;
                };
                if !cam.contains(&q, 0.0) {
                    continue;
                }
                let noise = Vec2::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
                // 15 % outliers: a random pixel in frame k.
                let q = if rng.random_bool(0.15) {
                    Vec2::new(rng.random_range(0.0..416.0), rng.random_range(0.0..128.0))
                } else {
                    q + noise
                };
                p0.push(p);
                uv0.push(uv);
                uvk.push(q);
            }
            assert!(
                p0.len() > 300,
                "frame {frame}: {} correspondences",
                p0.len()
            );
            // The LiDAR points lie mostly on the road (a plane) and the image is 416x128, so F can
            // be ill-determined: the initialiser must then refuse, never accept a wrong motion.
            match initialize(&cam, &uv0, &uvk, &TwoViewParams::default(), &mut rng) {
                Ok(res) => {
                    let r_err =
                        crate::so3::angle(&(res.T_c2_c1.rotation * T_ck_c0.rotation.transpose()));
                    let t_err = res
                        .T_c2_c1
                        .translation
                        .dot(&T_ck_c0.translation.normalize())
                        .clamp(-1.0, 1.0)
                        .acos();
                    assert!(
                        r_err < ACCEPTED_ROTATION_TOL && t_err < 0.05,
                        "frame {frame}: accepted a wrong motion: rotation {r_err} rad, translation direction {t_err} rad"
                    );
                    initialised += 1;
                }
                Err(GeometryError::Degenerate(_)) => {}
                Err(e) => panic!("frame {frame}: unexpected error {e}"),
            }
            // Relocalisation: PnP from the metric LiDAR points recovers the metric pose.
            let s2 = vec![1.0; p0.len()];
            let pnp =
                pnp_ransac(&cam, &p0, &uvk, &s2, &PnpRansacParams::default(), &mut rng).unwrap();
            let d = pnp.T_c_w.compose(&T_ck_c0.inverse());
            assert!(
                d.rotation_angle() < 2e-3,
                "frame {frame}: PnP rotation error {}",
                d.rotation_angle()
            );
            assert!(
                d.translation.norm() < 0.05,
                "frame {frame}: PnP translation error {} m of {} m",
                d.translation.norm(),
                T_ck_c0.translation.norm()
            );
        }
        eprintln!(
            "two-view initialisation accepted {initialised} of {} frame pairs",
            FRAMES.len()
        );
    }
}
