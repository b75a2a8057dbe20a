//! Closed-form absolute orientation (Horn, "Closed-form solution of absolute orientation using
//! unit quaternions", JOSA A 1987) and the RANSAC around it that ORB-SLAM2's `Sim3Solver` uses
//! for loop closing.
//!
//! Given 3-D–3-D correspondences `p_aᵢ ↔ p_bᵢ`, find `S_a_b` (scale s, rotation R, translation t)
//! minimising `Σ‖p_aᵢ − (s R p_bᵢ + t)‖²`. With centred points `a'ᵢ = p_aᵢ − ā`, `b'ᵢ = p_bᵢ − b̄`
//! and the cross-covariance `S = Σ b'ᵢ a'ᵢᵀ` (entries S_xy = Σ b'ₓ a'_y), the rotation is the unit
//! quaternion q maximising `qᵀ N q` with the symmetric 4×4
//! ```text
//! N = [ Sxx+Syy+Szz   Syz−Szy       Szx−Sxz       Sxy−Syx     ]
//!     [ Syz−Szy       Sxx−Syy−Szz   Sxy+Syx       Szx+Sxz     ]
//!     [ Szx−Sxz       Sxy+Syx      −Sxx+Syy−Szz   Syz+Szy     ]
//!     [ Sxy−Syx       Szx+Sxz       Syz+Szy      −Sxx−Syy+Szz ]
//! ```
//! i.e. its eigenvector of the largest eigenvalue. The scale is ORB-SLAM2's (Horn's asymmetric
//! form) `s = Σ a'ᵢ·(R b'ᵢ) / Σ‖b'ᵢ‖²`, or 1 for SE(3) (stereo/RGB-D: `mbFixScale`), and
//! `t = ā − s R b̄`. A unique rotation needs three non-collinear points: when the two largest
//! eigenvalues of N coincide the problem is degenerate.
//!
//! RANSAC (ORB-SLAM2 `LoopClosing::ComputeSim3`: `SetRansacParameters(0.99, 20, 300)`): minimal
//! sets of 3, a correspondence is an inlier when its point reprojects within
//! `χ²(2 dof, 99 %) = 9.210 · σ²` *in both keyframes* (`S_c1_c2 p_c2` into keyframe 1 and
//! `S_c2_c1 p_c1` into keyframe 2), at least 20 inliers, at most 300 iterations.

use crate::pnp::ransac_iterations;
use crate::{GeometryError, Mat3, PinholeCamera, Result, Sim3, Vec2, Vec3};
use nalgebra::{Matrix4, UnitQuaternion};
use rand::Rng;

/// χ² at 99 % for 2 degrees of freedom (ORB-SLAM2 `Sim3Solver`: `mvnMaxError = 9.210 σ²`).
pub const CHI2_2DOF_99: f64 = 9.210;
/// Minimal set of the absolute orientation (three non-collinear points).
pub const HORN_MIN_SET: usize = 3;
/// Relative gap below which the two largest eigenvalues of N are considered equal.
const EIGEN_GAP_TOL: f64 = 1e-9;

/// Closed-form `S_a_b` with `p_a ≈ s R p_b + t` (scale fixed to 1 unless `with_scale`).
pub fn absolute_orientation(p_a: &[Vec3], p_b: &[Vec3], with_scale: bool) -> Result<Sim3> {
    if p_a.len() != p_b.len() {
        return Err(GeometryError::LengthMismatch {
            what: "absolute orientation correspondences",
            a: p_a.len(),
            b: p_b.len(),
        });
    }
    if p_a.len() < HORN_MIN_SET {
        return Err(GeometryError::TooFew {
            what: "absolute orientation correspondences",
            needed: HORN_MIN_SET,
            got: p_a.len(),
        });
    }
    if !p_a
        .iter()
        .chain(p_b)
        .all(|p| p.iter().all(|v| v.is_finite()))
    {
        return Err(GeometryError::NonFinite(
            "absolute orientation correspondences",
        ));
    }
    let n = p_a.len() as f64;
    let ca = p_a.iter().fold(Vec3::zeros(), |s, p| s + p) / n;
    let cb = p_b.iter().fold(Vec3::zeros(), |s, p| s + p) / n;
    let mut m = Mat3::zeros();
    let mut var_b = 0.0;
    for (a, b) in p_a.iter().zip(p_b) {
        let (a, b) = (a - ca, b - cb);
        m += b * a.transpose();
        var_b += b.norm_squared();
    }
    if var_b <= f64::EPSILON * (1.0 + cb.norm_squared()) {
        return Err(GeometryError::Degenerate(
            "absolute orientation: all points coincide".into(),
        ));
    }
    let (sxx, sxy, sxz) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (syx, syy, syz) = (m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let (szx, szy, szz) = (m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    #[rustfmt::skip]
    let nm = Matrix4::new(
        sxx + syy + szz, syz - szy,        szx - sxz,        sxy - syx,
        syz - szy,       sxx - syy - szz,  sxy + syx,        szx + sxz,
        szx - sxz,       sxy + syx,       -sxx + syy - szz,  syz + szy,
        sxy - syx,       szx + sxz,        syz + szy,       -sxx - syy + szz,
    );
    let eig = nm.symmetric_eigen();
    let mut order = [0usize, 1, 2, 3];
    order.sort_by(|&i, &j| eig.eigenvalues[j].total_cmp(&eig.eigenvalues[i]));
    let (l0, l1) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
    let spread = eig.eigenvalues.iter().map(|v| v.abs()).fold(0.0, f64::max);
    if spread <= 0.0 || (l0 - l1) <= EIGEN_GAP_TOL * spread {
        return Err(GeometryError::Degenerate(
            "absolute orientation: points are collinear, the rotation is not unique".into(),
        ));
    }
    let q = eig.eigenvectors.column(order[0]);
    let quat = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    let r = quat.to_rotation_matrix().into_inner();
    let scale = if with_scale {
        let num: f64 = p_a
            .iter()
            .zip(p_b)
            .map(|(a, b)| (a - ca).dot(&(r * (b - cb))))
            .sum();
        let s = num / var_b;
        if !(s > 0.0 && s.is_finite()) {
            return Err(GeometryError::Degenerate(format!(
                "absolute orientation: scale {s} is not positive"
            )));
        }
        s
    } else {
        1.0
    };
    Ok(Sim3::new(r, ca - r * cb * scale, scale))
}

/// The inputs of [`sim3_ransac`]: matched map points of two keyframes, in their camera frames,
/// with the pixels at which each keyframe observes them and the keypoint variances.
#[derive(Debug, Clone, Copy)]
pub struct Sim3Problem<'a> {
    /// Camera of keyframe 1.
    pub camera1: &'a PinholeCamera,
    /// Camera of keyframe 2.
    pub camera2: &'a PinholeCamera,
    /// Points in the frame of camera 1.
    pub p_c1: &'a [Vec3],
    /// The matching points in the frame of camera 2.
    pub p_c2: &'a [Vec3],
    /// Pixels in keyframe 1.
    pub uv1: &'a [Vec2],
    /// Pixels in keyframe 2.
    pub uv2: &'a [Vec2],
    /// Variance (pixels²) of each keypoint in keyframe 1.
    pub sigma2_1: &'a [f64],
    /// Variance (pixels²) of each keypoint in keyframe 2.
    pub sigma2_2: &'a [f64],
}

/// RANSAC parameters of [`sim3_ransac`]. Defaults: ORB-SLAM2's loop closing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3RansacParams {
    /// Probability that at least one minimal set is outlier-free (0.99).
    pub probability: f64,
    /// Minimum number of inliers (20).
    pub min_inliers: usize,
    /// Maximum number of iterations (300).
    pub max_iterations: usize,
    /// χ² threshold on the squared reprojection error / σ² in each keyframe (9.210).
    pub chi2: f64,
    /// Estimate SE(3) only (stereo/RGB-D: scale is observable) instead of Sim(3).
    pub fix_scale: bool,
}

impl Default for Sim3RansacParams {
    fn default() -> Self {
        Self {
            probability: 0.99,
            min_inliers: 20,
            max_iterations: 300,
            chi2: CHI2_2DOF_99,
            fix_scale: false,
        }
    }
}

/// The outcome of [`sim3_ransac`].
#[derive(Debug, Clone, PartialEq)]
pub struct Sim3Result {
    /// `p_c1 = S_c1_c2 p_c2`.
    pub S_c1_c2: Sim3,
    /// Inlier flag per correspondence.
    pub inliers: Vec<bool>,
    /// Number of inliers.
    pub n_inliers: usize,
    /// Iterations run.
    pub iterations: usize,
}

/// Every slice of the problem has the length of `p_c1`.
pub(crate) fn check_problem(p: &Sim3Problem) -> Result<()> {
    let n = p.p_c1.len();
    for (what, len) in [
        ("Sim3 p_c2", p.p_c2.len()),
        ("Sim3 uv1", p.uv1.len()),
        ("Sim3 uv2", p.uv2.len()),
        ("Sim3 sigma2_1", p.sigma2_1.len()),
        ("Sim3 sigma2_2", p.sigma2_2.len()),
    ] {
        if len != n {
            return Err(GeometryError::LengthMismatch { what, a: n, b: len });
        }
    }
    Ok(())
}

/// Inlier flags of `S_c1_c2` by reprojection in both keyframes.
pub fn sim3_inliers(problem: &Sim3Problem, S_c1_c2: &Sim3, chi2: f64) -> Vec<bool> {
    let S_c2_c1 = S_c1_c2.inverse();
    (0..problem.p_c1.len())
        .map(|i| {
            let in1 = problem
                .camera1
                .project(&S_c1_c2.transform_point(&problem.p_c2[i]))
                .is_some_and(|q| (q - problem.uv1[i]).norm_squared() < chi2 * problem.sigma2_1[i]);
            let in2 = problem
                .camera2
                .project(&S_c2_c1.transform_point(&problem.p_c1[i]))
                .is_some_and(|q| (q - problem.uv2[i]).norm_squared() < chi2 * problem.sigma2_2[i]);
            in1 && in2
        })
        .collect()
}

/// Horn's closed form inside RANSAC, as ORB-SLAM2's `Sim3Solver::iterate`, followed by a
/// re-estimation from all inliers.
pub fn sim3_ransac<R: Rng>(
    problem: &Sim3Problem,
    params: &Sim3RansacParams,
    rng: &mut R,
) -> Result<Sim3Result> {
    check_problem(problem)?;
    let n = problem.p_c1.len();
    if n < HORN_MIN_SET.max(params.min_inliers) {
        return Err(GeometryError::TooFew {
            what: "Sim3 correspondences",
            needed: HORN_MIN_SET.max(params.min_inliers),
            got: n,
        });
    }
    let with_scale = !params.fix_scale;
    let epsilon = params.min_inliers as f64 / n as f64;
    let mut needed = ransac_iterations(
        params.probability,
        epsilon,
        HORN_MIN_SET,
        params.max_iterations,
    );
    let mut best: Option<(usize, Vec<bool>, Sim3)> = None;
    let mut it = 0;
    while it < needed {
        it += 1;
        let idx = rand::seq::index::sample(rng, n, HORN_MIN_SET);
        let a: Vec<Vec3> = idx.iter().map(|i| problem.p_c1[i]).collect();
        let b: Vec<Vec3> = idx.iter().map(|i| problem.p_c2[i]).collect();
        let Ok(s) = absolute_orientation(&a, &b, with_scale) else {
            continue;
        };
        let flags = sim3_inliers(problem, &s, params.chi2);
        let count = flags.iter().filter(|&&f| f).count();
        if best.as_ref().is_none_or(|(c, _, _)| count > *c) {
            if count >= params.min_inliers {
                needed = needed.min(ransac_iterations(
                    params.probability,
                    count as f64 / n as f64,
                    HORN_MIN_SET,
                    params.max_iterations,
                ));
            }
            best = Some((count, flags, s));
        }
    }
    let (count, flags, s_best) = best.unwrap_or((0, vec![false; n], Sim3::identity()));
    if count < params.min_inliers {
        return Err(GeometryError::Degenerate(format!(
            "Sim3 RANSAC: best transform has {count} inliers after {it} iterations, need {}",
            params.min_inliers
        )));
    }
    let a: Vec<Vec3> = (0..n)
        .filter(|&i| flags[i])
        .map(|i| problem.p_c1[i])
        .collect();
    let b: Vec<Vec3> = (0..n)
        .filter(|&i| flags[i])
        .map(|i| problem.p_c2[i])
        .collect();
    let s = absolute_orientation(&a, &b, with_scale)?;
    let flags2 = sim3_inliers(problem, &s, params.chi2);
    let count2 = flags2.iter().filter(|&&f| f).count();
    // Keep the refit only if it does not lose support.
    let (s, flags, count) = if count2 >= count {
        (s, flags2, count2)
    } else {
        (s_best, flags, count)
    };
    Ok(Sim3Result {
        S_c1_c2: s,
        inliers: flags,
        n_inliers: count,
        iterations: it,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Se3;
    use nalgebra::Vector6;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn random_points(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec3> {
        (0..n)
            .map(|_| {
                Vec3::new(
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(5.0..25.0),
                )
            })
            .collect()
    }

    fn gt() -> Sim3 {
        let se3 = Se3::exp(&Vector6::new(0.4, -0.1, 1.5, 0.1, 0.3, -0.05));
        Sim3::new(se3.rotation, se3.translation, 1.7)
    }

    #[test]
    fn recovers_sim3_and_se3_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let b = random_points(&mut rng, 10);
        let s = gt();
        let a: Vec<Vec3> = b.iter().map(|p| s.transform_point(p)).collect();
        let est = absolute_orientation(&a, &b, true).unwrap();
        assert!((est.scale - 1.7).abs() < 1e-10);
        assert!((est.rotation - s.rotation).norm() < 1e-10);
        assert!((est.translation - s.translation).norm() < 1e-9);
        // Minimal set of 3.
        let est3 = absolute_orientation(&a[..3], &b[..3], true).unwrap();
        assert!((est3.rotation - s.rotation).norm() < 1e-9);
        // SE(3): scale fixed to 1 on a rigid motion.
        let r = Sim3::new(s.rotation, s.translation, 1.0);
        let a1: Vec<Vec3> = b.iter().map(|p| r.transform_point(p)).collect();
        let est1 = absolute_orientation(&a1, &b, false).unwrap();
        assert_eq!(est1.scale, 1.0);
        assert!((est1.translation - s.translation).norm() < 1e-9);
    }

    #[test]
    fn agrees_with_umeyama_on_noisy_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let b = random_points(&mut rng, 50);
        let s = gt();
        let a: Vec<Vec3> = b
            .iter()
            .map(|p| {
                s.transform_point(p)
                    + Vec3::new(
                        rng.random_range(-0.05..0.05),
                        rng.random_range(-0.05..0.05),
                        0.0,
                    )
            })
            .collect();
        let h = absolute_orientation(&a, &b, false).unwrap();
        let u = crate::align::umeyama(&b, &a, false).unwrap();
        assert!((h.rotation - u.rotation).norm() < 1e-9);
        assert!((h.translation - u.translation).norm() < 1e-8);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let line: Vec<Vec3> = (0..5)
            .map(|i| Vec3::new(i as f64, 2.0 * i as f64, 1.0))
            .collect();
        assert!(matches!(
            absolute_orientation(&line, &line, true),
            Err(GeometryError::Degenerate(_))
        ));
        let same = vec![Vec3::new(1.0, 1.0, 1.0); 4];
        assert!(matches!(
            absolute_orientation(&same, &same, true),
            Err(GeometryError::Degenerate(_))
        ));
        assert!(matches!(
            absolute_orientation(&same[..2], &same[..2], true),
            Err(GeometryError::TooFew {
                needed: 3,
                got: 2,
                ..
            })
        ));
        assert!(matches!(
            absolute_orientation(&same, &same[..3], true),
            Err(GeometryError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn ransac_finds_the_loop_transform_among_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let cam = PinholeCamera::new(718.856, 718.856, 607.19, 185.22, 1241, 376).unwrap();
        let s12 = gt();
        let s21 = s12.inverse();
        let (mut p1, mut p2, mut uv1, mut uv2) = (vec![], vec![], vec![], vec![]);
        while p1.len() < 100 {
            let q2 = Vec3::new(
                rng.random_range(-6.0..6.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(5.0..20.0),
            );
            let q1 = s12.transform_point(&q2);
            if let (Some(a), Some(b)) = (cam.project(&q1), cam.project(&q2)) {
                p1.push(q1);
                p2.push(q2);
                uv1.push(a);
                uv2.push(b);
            }
        }
        // 30 % outliers: wrong map point in keyframe 2.
        let mut outlier = [false; 100];
        for i in (0..100).filter(|i| i % 10 < 3) {
            p2[i] = s21.transform_point(&p1[(i + 37) % 100]) + Vec3::new(0.5, 0.2, 1.0);
            outlier[i] = true;
        }
        let s2 = vec![1.0; 100];
        let problem = Sim3Problem {
            camera1: &cam,
            camera2: &cam,
            p_c1: &p1,
            p_c2: &p2,
            uv1: &uv1,
            uv2: &uv2,
            sigma2_1: &s2,
            sigma2_2: &s2,
        };
        let res = sim3_ransac(&problem, &Sim3RansacParams::default(), &mut rng).unwrap();
        assert!(
            (res.S_c1_c2.scale - 1.7).abs() < 1e-6,
            "scale {}",
            res.S_c1_c2.scale
        );
        assert!((res.S_c1_c2.rotation - s12.rotation).norm() < 1e-6);
        assert_eq!(res.n_inliers, 70);
        assert!((0..100).all(|i| res.inliers[i] != outlier[i]));
        // With the scale fixed, a Sim3 with s = 1.7 cannot be explained: too few inliers.
        let fixed = Sim3RansacParams {
            fix_scale: true,
            ..Default::default()
        };
        let err = sim3_ransac(&problem, &fixed, &mut rng).unwrap_err();
        assert!(err.to_string().contains("inliers"), "{err}");
    }
}
