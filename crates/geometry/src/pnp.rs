//! Perspective-n-Point: the camera pose `T_c_w` from n ≥ 4 world points `p_w` and their pixels.
//!
//! **EPnP** (Lepetit, Moreno-Noguer & Fua, IJCV 2009). Every world point is written as a
//! barycentric combination `p_w = Σⱼ αⱼ c_wⱼ` of four control points (the centroid and the
//! three principal axes of the cloud, scaled by their standard deviation). The same αⱼ hold in
//! the camera frame, so each pixel with normalised coordinates (x, y) gives two linear equations
//! in the twelve unknown camera-frame control coordinates:
//! `Σⱼ αⱼ (cⱼˣ − x cⱼᶻ) = 0`, `Σⱼ αⱼ (cⱼʸ − y cⱼᶻ) = 0`, i.e. `M c = 0` with M of size 2n × 12.
//! The solution lies in the span of the (up to) four right singular vectors `vₖ` of M with the
//! smallest singular values: `c = Σₖ βₖ vₖ`. The βₖ are fixed by the six inter-control-point
//! distances, which a rigid motion preserves: `‖cₐ − c_b‖² = ‖c_wₐ − c_w_b‖²`. Like the paper we
//! start from the closed forms for N = 1, 2, 3 null vectors (linearised in the products βₖβₗ),
//! refine each with Gauss–Newton on all four βₖ, recover the camera-frame points, align them to
//! the world points (Umeyama / Horn, no scale) and keep the candidate with the lowest
//! reprojection error. A final Gauss–Newton on the reprojection error over SE(3) (left
//! perturbation `exp(δ) T_c_w`, δ = (ρ, ω)) polishes the pose.
//!
//! **RANSAC** as ORB-SLAM2's `PnPsolver` used for relocalisation (Mur-Artal & Tardós 2017,
//! `SetRansacParameters(0.99, 10, 300, 4, 0.5, 5.991)`): minimal sets of 4, inliers when the
//! squared reprojection error is below `χ²(2 dof, 95 %) · σ²` with σ² the keypoint's
//! pyramid-level variance, at most 300 iterations, at least 10 inliers; the iteration count is
//! `log(1 − p) / log(1 − εⁿ)` with ε the best inlier ratio so far (at least 0.5 a priori, as
//! ORB-SLAM2's `epsilon`). The pose is re-estimated from all inliers at the end.
//! The random generator is passed in, so results are reproducible.

use crate::align::umeyama;
use crate::{GeometryError, Mat3, PinholeCamera, Result, Se3, Vec2, Vec3};
use nalgebra::{Matrix4, SMatrix, SVector, Vector4, Vector6};
use rand::Rng;

/// χ² at 95 % for 2 degrees of freedom (ORB-SLAM2's reprojection threshold, pixels² / σ²).
pub const CHI2_2DOF_95: f64 = 5.991;
/// Size of the minimal set of EPnP (ORB-SLAM2's `mRansacMinSet`).
pub const PNP_MIN_SET: usize = 4;
/// Gauss–Newton iterations for the βₖ of EPnP (the paper uses 5; more is harmless).
const BETA_GN_ITERATIONS: usize = 10;
/// Gauss–Newton iterations of the final pose refinement.
const POSE_GN_ITERATIONS: usize = 10;
/// Relative floor of a control-point axis length, so that planar clouds keep an invertible
/// barycentric basis (any four non-coplanar control points are valid in EPnP).
const MIN_AXIS_RATIO: f64 = 1e-2;

/// RANSAC parameters of PnP. Defaults: ORB-SLAM2's relocalisation (`Tracking::Relocalization`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpRansacParams {
    /// Probability that at least one minimal set is outlier-free (0.99).
    pub probability: f64,
    /// Minimum number of inliers for a pose to be accepted (10).
    pub min_inliers: usize,
    /// Maximum number of RANSAC iterations (300).
    pub max_iterations: usize,
    /// A-priori inlier ratio used before any model is found (ORB-SLAM2's `epsilon`, 0.5).
    pub epsilon: f64,
    /// χ² threshold; a correspondence is an inlier when `err² < chi2 · σ²` (5.991).
    pub chi2: f64,
}

impl Default for PnpRansacParams {
    fn default() -> Self {
        Self {
            probability: 0.99,
            min_inliers: 10,
            max_iterations: 300,
            epsilon: 0.5,
            chi2: CHI2_2DOF_95,
        }
    }
}

/// The outcome of [`pnp_ransac`].
#[derive(Debug, Clone, PartialEq)]
pub struct PnpResult {
    /// World → camera pose.
    pub T_c_w: Se3,
    /// Inlier flag per correspondence.
    pub inliers: Vec<bool>,
    /// Number of inliers.
    pub n_inliers: usize,
    /// RANSAC iterations run.
    pub iterations: usize,
}

fn check_inputs(p_w: &[Vec3], uv: &[Vec2], needed: usize) -> Result<()> {
    if p_w.len() != uv.len() {
        return Err(GeometryError::LengthMismatch {
            what: "PnP points vs pixels",
            a: p_w.len(),
            b: uv.len(),
        });
    }
    if p_w.len() < needed {
        return Err(GeometryError::TooFew {
            what: "PnP correspondences",
            needed,
            got: p_w.len(),
        });
    }
    if !p_w.iter().all(|p| p.iter().all(|v| v.is_finite()))
        || !uv.iter().all(|p| p.iter().all(|v| v.is_finite()))
    {
        return Err(GeometryError::NonFinite("PnP correspondences"));
    }
    Ok(())
}

/// Squared reprojection error of `p_w` under `T_c_w`; infinite behind the camera.
pub fn reprojection_error2(camera: &PinholeCamera, T_c_w: &Se3, p_w: &Vec3, uv: &Vec2) -> f64 {
    match camera.project(&T_c_w.transform_point(p_w)) {
        Some(q) => (q - uv).norm_squared(),
        None => f64::INFINITY,
    }
}

/// EPnP on all the given correspondences (n ≥ 4), followed by a Gauss–Newton refinement.
pub fn epnp(camera: &PinholeCamera, p_w: &[Vec3], uv: &[Vec2]) -> Result<Se3> {
    check_inputs(p_w, uv, PNP_MIN_SET)?;
    let n = p_w.len();
    // Control points: centroid + principal axes scaled by their standard deviation.
    let centroid = p_w.iter().fold(Vec3::zeros(), |a, p| a + p) / n as f64;
    let mut cov = Mat3::zeros();
    for p in p_w {
        let d = p - centroid;
        cov += d * d.transpose();
    }
    cov /= n as f64;
    let eig = cov.symmetric_eigen();
    let max_ev = eig.eigenvalues.max().max(0.0);
    if max_ev <= f64::EPSILON {
        return Err(GeometryError::Degenerate(
            "PnP: all world points coincide".into(),
        ));
    }
    let max_axis = max_ev.sqrt();
    let mut c_w = [centroid; 4];
    for j in 0..3 {
        let len = eig.eigenvalues[j]
            .max(0.0)
            .sqrt()
            .max(MIN_AXIS_RATIO * max_axis);
        c_w[j + 1] = centroid + eig.eigenvectors.column(j).into_owned() * len;
    }
    let basis = Mat3::from_columns(&[c_w[1] - c_w[0], c_w[2] - c_w[0], c_w[3] - c_w[0]]);
    let basis_inv = basis
        .try_inverse()
        .ok_or_else(|| GeometryError::Degenerate("PnP: control points are coplanar".into()))?;
    let alphas: Vec<[f64; 4]> = p_w
        .iter()
        .map(|p| {
            let a = basis_inv * (p - c_w[0]);
            [1.0 - a.x - a.y - a.z, a.x, a.y, a.z]
        })
        .collect();
    // MᵀM accumulated directly (12x12), rows [αⱼ, 0, −αⱼ x] and [0, αⱼ, −αⱼ y].
    let mut mtm = SMatrix::<f64, 12, 12>::zeros();
    for (a, q) in alphas.iter().zip(uv) {
        let x = (q.x - camera.cx) / camera.fx;
        let y = (q.y - camera.cy) / camera.fy;
        let mut r0 = SVector::<f64, 12>::zeros();
        let mut r1 = SVector::<f64, 12>::zeros();
        for j in 0..4 {
            r0[3 * j] = a[j];
            r0[3 * j + 2] = -a[j] * x;
            r1[3 * j + 1] = a[j];
            r1[3 * j + 2] = -a[j] * y;
        }
        mtm += r0 * r0.transpose() + r1 * r1.transpose();
    }
    let eig = mtm.symmetric_eigen();
    let mut order: Vec<usize> = (0..12).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let v: Vec<SVector<f64, 12>> = order[..4]
        .iter()
        .map(|&i| eig.eigenvectors.column(i).into_owned())
        .collect();
    // The six control-point pairs, their world distances² and the null-vector differences.
    let pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
    let sub =
        |vec: &SVector<f64, 12>, j: usize| Vec3::new(vec[3 * j], vec[3 * j + 1], vec[3 * j + 2]);
    let d2: Vec<f64> = pairs
        .iter()
        .map(|&(a, b)| (c_w[a] - c_w[b]).norm_squared())
        .collect();
    let diffs: Vec<[Vec3; 4]> = pairs
        .iter()
        .map(|&(a, b)| std::array::from_fn(|k| sub(&v[k], a) - sub(&v[k], b)))
        .collect();

    let mut inits: Vec<Vector4<f64>> = Vec::new();
    // N = 1: β₀ from ‖β₀ S₀‖ = d.
    let (num, den) = diffs
        .iter()
        .zip(&d2)
        .fold((0.0, 0.0), |(n_, d_), (s, &dd)| {
            (n_ + s[0].norm() * dd.sqrt(), d_ + s[0].norm_squared())
        });
    if den > 0.0 {
        inits.push(Vector4::new(num / den, 0.0, 0.0, 0.0));
    }
    // N = 2 and N = 3: linear least squares in the products βₖβₗ.
    for nv in [2usize, 3] {
        let prods: Vec<(usize, usize)> =
            (0..nv).flat_map(|k| (k..nv).map(move |l| (k, l))).collect();
        let mut l_mat = nalgebra::DMatrix::<f64>::zeros(6, prods.len());
        for (r, s) in diffs.iter().enumerate() {
            for (c, &(k, l)) in prods.iter().enumerate() {
                let f = if k == l { 1.0 } else { 2.0 };
                l_mat[(r, c)] = f * s[k].dot(&s[l]);
            }
        }
        let rhs = nalgebra::DVector::from_column_slice(&d2);
        let Ok(sol) = l_mat.clone().svd(true, true).solve(&rhs, 1e-12) else {
            continue;
        };
        let mut beta = Vector4::zeros();
        for (c, &(k, l)) in prods.iter().enumerate() {
            if k == l {
                beta[k] = sol[c].abs().sqrt();
            }
        }
        for (c, &(k, l)) in prods.iter().enumerate() {
            if k == 0 && l > 0 && sol[c] < 0.0 {
                beta[l] = -beta[l];
            }
        }
        inits.push(beta);
    }

    let mut best: Option<(f64, Se3)> = None;
    for init in inits {
        let beta = refine_betas(init, &diffs, &d2);
        let Some(pose) = pose_from_betas(&beta, &v, &alphas, p_w) else {
            continue;
        };
        let err: f64 = p_w
            .iter()
            .zip(uv)
            .map(|(p, q)| reprojection_error2(camera, &pose, p, q))
            .sum();
        if err.is_finite() && best.as_ref().is_none_or(|(e, _)| err < *e) {
            best = Some((err, pose));
        }
    }
    let (_, pose) = best.ok_or_else(|| {
        GeometryError::Degenerate(
            "EPnP: no candidate pose puts the points in front of the camera".into(),
        )
    })?;
    Ok(refine_pose(camera, p_w, uv, &pose))
}

/// Gauss–Newton on the four βₖ: residuals `‖Σ βₖ Sₖ‖² − d²` over the six pairs.
fn refine_betas(mut beta: Vector4<f64>, diffs: &[[Vec3; 4]], d2: &[f64]) -> Vector4<f64> {
    for _ in 0..BETA_GN_ITERATIONS {
        let mut jtj = Matrix4::zeros();
        let mut jtr = Vector4::zeros();
        for (s, &dd) in diffs.iter().zip(d2) {
            let c = s[0] * beta[0] + s[1] * beta[1] + s[2] * beta[2] + s[3] * beta[3];
            let r = c.norm_squared() - dd;
            let j = Vector4::new(
                2.0 * c.dot(&s[0]),
                2.0 * c.dot(&s[1]),
                2.0 * c.dot(&s[2]),
                2.0 * c.dot(&s[3]),
            );
            jtj += j * j.transpose();
            jtr += j * r;
        }
        // Tiny damping: with 4 points the problem can be rank-deficient.
        let scale = jtj.trace().max(f64::MIN_POSITIVE) * 1e-12;
        jtj += Matrix4::identity() * scale;
        match jtj.cholesky() {
            Some(ch) => {
                let step = ch.solve(&jtr);
                beta -= step;
                if step.norm() < 1e-14 * beta.norm().max(1.0) {
                    break;
                }
            }
            None => break,
        }
    }
    beta
}

fn pose_from_betas(
    beta: &Vector4<f64>,
    v: &[SVector<f64, 12>],
    alphas: &[[f64; 4]],
    p_w: &[Vec3],
) -> Option<Se3> {
    let c: SVector<f64, 12> = v[0] * beta[0] + v[1] * beta[1] + v[2] * beta[2] + v[3] * beta[3];
    let ctrl: [Vec3; 4] = std::array::from_fn(|j| Vec3::new(c[3 * j], c[3 * j + 1], c[3 * j + 2]));
    let mut p_c: Vec<Vec3> = alphas
        .iter()
        .map(|a| ctrl[0] * a[0] + ctrl[1] * a[1] + ctrl[2] * a[2] + ctrl[3] * a[3])
        .collect();
    // The null space fixes c only up to sign: the points must lie in front of the camera.
    let mean_z = p_c.iter().map(|p| p.z).sum::<f64>() / p_c.len() as f64;
    if mean_z < 0.0 {
        p_c.iter_mut().for_each(|p| *p = -*p);
    }
    let sim = umeyama(p_w, &p_c, false).ok()?;
    let pose = Se3::new(sim.rotation, sim.translation);
    pose.translation
        .iter()
        .all(|x| x.is_finite())
        .then_some(pose)
}

/// Gauss–Newton on the summed squared reprojection error over SE(3), left perturbation.
/// Returns the input pose if no step improves it.
pub fn refine_pose(camera: &PinholeCamera, p_w: &[Vec3], uv: &[Vec2], T_c_w: &Se3) -> Se3 {
    let cost = |pose: &Se3| -> f64 {
        p_w.iter()
            .zip(uv)
            .map(|(p, q)| reprojection_error2(camera, pose, p, q))
            .sum()
    };
    let mut pose = *T_c_w;
    let mut current = cost(&pose);
    for _ in 0..POSE_GN_ITERATIONS {
        let mut h = nalgebra::Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for (p, q) in p_w.iter().zip(uv) {
            if let Some((proj, j, _)) = camera.project_jacobians_world(&pose, p) {
                let r = proj - q;
                h += j.transpose() * j;
                g += j.transpose() * r;
            }
        }
        let Some(ch) = h.cholesky() else { break };
        let delta = -ch.solve(&g);
        let candidate = pose.retract_left(&delta);
        let c = cost(&candidate);
        if c.partial_cmp(&current) != Some(std::cmp::Ordering::Less) {
            break;
        }
        let converged = current - c < 1e-12 * current.max(1e-30);
        pose = candidate;
        current = c;
        if converged {
            break;
        }
    }
    pose
}

/// Number of RANSAC iterations for confidence `p`, inlier ratio `w`, minimal set `m`.
pub fn ransac_iterations(probability: f64, inlier_ratio: f64, min_set: usize, max: usize) -> usize {
    let w = inlier_ratio.clamp(0.0, 1.0).powi(min_set as i32);
    if w >= 1.0 - f64::EPSILON {
        return 1;
    }
    if w <= 0.0 {
        return max;
    }
    let k = ((1.0 - probability).ln() / (1.0 - w).ln()).ceil();
    if k.is_finite() && k >= 1.0 {
        (k as usize).min(max)
    } else {
        max
    }
}

/// EPnP inside RANSAC (ORB-SLAM2 relocalisation). `sigma2[i]` is the variance (pixels²) of the
/// keypoint of correspondence i (ORB-SLAM2: the squared scale factor of its pyramid level).
pub fn pnp_ransac<R: Rng>(
    camera: &PinholeCamera,
    p_w: &[Vec3],
    uv: &[Vec2],
    sigma2: &[f64],
    params: &PnpRansacParams,
    rng: &mut R,
) -> Result<PnpResult> {
    check_inputs(p_w, uv, PNP_MIN_SET.max(params.min_inliers))?;
    if sigma2.len() != p_w.len() {
        return Err(GeometryError::LengthMismatch {
            what: "PnP points vs sigma²",
            a: p_w.len(),
            b: sigma2.len(),
        });
    }
    let n = p_w.len();
    let classify = |pose: &Se3| -> (Vec<bool>, usize) {
        let flags: Vec<bool> = (0..n)
            .map(|i| reprojection_error2(camera, pose, &p_w[i], &uv[i]) < params.chi2 * sigma2[i])
            .collect();
        let count = flags.iter().filter(|&&b| b).count();
        (flags, count)
    };
    let epsilon = params.epsilon.max(params.min_inliers as f64 / n as f64);
    let mut needed = ransac_iterations(
        params.probability,
        epsilon,
        PNP_MIN_SET,
        params.max_iterations,
    );
    let mut best: Option<(usize, Vec<bool>)> = None;
    let mut it = 0;
    while it < needed {
        it += 1;
        let idx = rand::seq::index::sample(rng, n, PNP_MIN_SET);
        let sp: Vec<Vec3> = idx.iter().map(|i| p_w[i]).collect();
        let su: Vec<Vec2> = idx.iter().map(|i| uv[i]).collect();
        let Ok(pose) = epnp(camera, &sp, &su) else {
            continue;
        };
        let (flags, count) = classify(&pose);
        if best.as_ref().is_none_or(|(c, _)| count > *c) {
            if count >= params.min_inliers {
                let ratio = count as f64 / n as f64;
                needed = needed.min(ransac_iterations(
                    params.probability,
                    ratio,
                    PNP_MIN_SET,
                    params.max_iterations,
                ));
            }
            best = Some((count, flags));
        }
    }
    let (count, flags) = best.unwrap_or((0, vec![false; n]));
    if count < params.min_inliers {
        return Err(GeometryError::Degenerate(format!(
            "PnP RANSAC: best pose has {count} inliers after {it} iterations, need {}",
            params.min_inliers
        )));
    }
    // Re-estimate from all inliers and re-classify (ORB-SLAM2's `Refine`).
    let ip: Vec<Vec3> = (0..n).filter(|&i| flags[i]).map(|i| p_w[i]).collect();
    let iu: Vec<Vec2> = (0..n).filter(|&i| flags[i]).map(|i| uv[i]).collect();
    let pose = epnp(camera, &ip, &iu)?;
    let (flags2, count2) = classify(&pose);
    if count2 < params.min_inliers {
        return Err(GeometryError::Degenerate(format!(
            "PnP RANSAC: refined pose keeps {count2} inliers, need {}",
            params.min_inliers
        )));
    }
    Ok(PnpResult {
        T_c_w: pose,
        inliers: flags2,
        n_inliers: count2,
        iterations: it,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(718.856, 718.856, 607.19, 185.22, 1241, 376).unwrap()
    }

    fn scene(rng: &mut ChaCha8Rng, n: usize, planar: bool) -> (Se3, Vec<Vec3>, Vec<Vec2>) {
        let T_c_w = Se3::exp(&Vector6::new(0.3, -0.2, 0.5, 0.05, -0.1, 0.02));
        let cam = camera();
        let T_w_c = T_c_w.inverse();
        let mut p_w = Vec::new();
        let mut uv = Vec::new();
        while p_w.len() < n {
            let p_c = Vec3::new(
                rng.random_range(-8.0..8.0),
                rng.random_range(-2.5..2.5),
                if planar {
                    12.0
                } else {
                    rng.random_range(4.0..30.0)
                },
            );
            if let Some(q) = cam.project(&p_c) {
                if cam.contains(&q, 0.0) {
                    p_w.push(T_w_c.transform_point(&p_c));
                    uv.push(q);
                }
            }
        }
        (T_c_w, p_w, uv)
    }

    fn pose_err(a: &Se3, b: &Se3) -> (f64, f64) {
        let d = a.compose(&b.inverse());
        (d.rotation_angle(), d.translation.norm())
    }

    #[test]
    fn epnp_exact_on_noise_free_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for n in [4, 6, 50] {
            let (gt, p_w, uv) = scene(&mut rng, n, false);
            let est = epnp(&camera(), &p_w, &uv).unwrap();
            let (r, t) = pose_err(&est, &gt);
            assert!(r < 1e-6 && t < 1e-5, "n={n}: rot {r} trans {t}");
        }
    }

    #[test]
    fn epnp_handles_a_planar_scene() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (gt, p_w, uv) = scene(&mut rng, 30, true);
        let est = epnp(&camera(), &p_w, &uv).unwrap();
        let (r, t) = pose_err(&est, &gt);
        assert!(r < 1e-6 && t < 1e-5, "rot {r} trans {t}");
    }

    #[test]
    fn ransac_rejects_outliers_and_recovers_the_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (gt, p_w, mut uv) = scene(&mut rng, 200, false);
        // One pixel of noise everywhere, 40 % outliers.
        for q in uv.iter_mut() {
            q.x += rng.random_range(-1.0..1.0);
            q.y += rng.random_range(-1.0..1.0);
        }
        let mut outlier = vec![false; uv.len()];
        for (i, q) in uv.iter_mut().enumerate() {
            if i % 5 < 2 {
                *q = Vec2::new(rng.random_range(0.0..1241.0), rng.random_range(0.0..376.0));
                outlier[i] = true;
            }
        }
        let sigma2 = vec![1.0; uv.len()];
        let res = pnp_ransac(
            &camera(),
            &p_w,
            &uv,
            &sigma2,
            &PnpRansacParams::default(),
            &mut rng,
        )
        .unwrap();
        let (r, t) = pose_err(&res.T_c_w, &gt);
        assert!(r < 2e-3 && t < 0.05, "rot {r} trans {t}");
        // Every true inlier kept (1 px noise ≪ √5.991 px) and almost no outlier accepted.
        let kept_in = (0..uv.len())
            .filter(|&i| !outlier[i] && res.inliers[i])
            .count();
        let kept_out = (0..uv.len())
            .filter(|&i| outlier[i] && res.inliers[i])
            .count();
        assert_eq!(kept_in, 120);
        assert!(kept_out <= 2, "{kept_out} outliers accepted");
        assert!(res.iterations <= 300);
    }

    #[test]
    fn ransac_is_reproducible_with_the_same_seed() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (_, p_w, mut uv) = scene(&mut rng, 60, false);
        for q in uv.iter_mut().step_by(3) {
            *q += Vec2::new(40.0, -25.0);
        }
        let s2 = vec![1.0; uv.len()];
        let p = PnpRansacParams::default();
        let a = pnp_ransac(
            &camera(),
            &p_w,
            &uv,
            &s2,
            &p,
            &mut ChaCha8Rng::seed_from_u64(9),
        )
        .unwrap();
        let b = pnp_ransac(
            &camera(),
            &p_w,
            &uv,
            &s2,
            &p,
            &mut ChaCha8Rng::seed_from_u64(9),
        )
        .unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn bad_inputs_are_clear_errors() {
        let cam = camera();
        let p = vec![Vec3::new(0.0, 0.0, 5.0); 3];
        let q = vec![Vec2::new(600.0, 180.0); 3];
        assert!(matches!(
            epnp(&cam, &p, &q),
            Err(GeometryError::TooFew {
                needed: 4,
                got: 3,
                ..
            })
        ));
        assert!(matches!(
            epnp(&cam, &p, &q[..2]),
            Err(GeometryError::LengthMismatch { .. })
        ));
        let p4 = vec![Vec3::new(1.0, 2.0, 5.0); 6];
        let q4 = vec![Vec2::new(600.0, 180.0); 6];
        assert!(matches!(
            epnp(&cam, &p4, &q4),
            Err(GeometryError::Degenerate(_))
        ));
        // Pure noise: no pose with 10 inliers.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (_, pw, _) = scene(&mut rng, 40, false);
        let junk: Vec<Vec2> = (0..40)
            .map(|_| Vec2::new(rng.random_range(0.0..1241.0), rng.random_range(0.0..376.0)))
            .collect();
        let err = pnp_ransac(
            &cam,
            &pw,
            &junk,
            &[1.0; 40],
            &PnpRansacParams::default(),
            &mut rng,
        )
        .unwrap_err();
        assert!(err.to_string().contains("inliers"), "{err}");
    }

    #[test]
    fn iteration_count_formula() {
        // ε = 0.5, m = 4: log(0.01)/log(1 − 1/16) = 71.4 → 72.
        assert_eq!(ransac_iterations(0.99, 0.5, 4, 300), 72);
        assert_eq!(ransac_iterations(0.99, 0.05, 4, 300), 300);
        assert_eq!(ransac_iterations(0.99, 1.0, 4, 300), 1);
    }
}
