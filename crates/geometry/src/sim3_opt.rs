//! Reprojection refinement of a loop's similarity (ORB-SLAM2's `Optimizer::OptimizeSim3`).
//!
//! Given the correspondences of a [`Sim3Problem`] (a point `p₁ᵢ` in the frame of camera 1 and
//! its match `p₂ᵢ` in the frame of camera 2, with the pixels `x₁ᵢ`, `x₂ᵢ` at which each camera
//! sees it and their variances σ²), find `S₁₂ = (s, R, t)` minimising the robust sum of both
//! reprojection errors
//! ```text
//! E(S₁₂) = Σᵢ ρ(e₁ᵢ) + ρ(e₂ᵢ),   e₁ᵢ = ‖x₁ᵢ − π₁(S₁₂ p₂ᵢ)‖² / σ²₁ᵢ,
//!                                 e₂ᵢ = ‖x₂ᵢ − π₂(S₁₂⁻¹ p₁ᵢ)‖² / σ²₂ᵢ,
//! ```
//! with Huber's ρ at `δ² = χ²` (ORB-SLAM2: `th2 = 10`, `δ = √th2`). A single reprojection
//! direction cannot see the scale (`π(sRp + t) = π(Rp + t/s)`); the inverse edge, which
//! projects camera 1's own points into camera 2, can — that is why the problem carries both.
//! Horn's closed form ([`crate::horn`]) weighs all 3-D points alike, so a point far from the
//! cameras, whose depth is uncertain, pulls the scale as much as a near one; the reprojection
//! errors weigh each point by how well it is actually seen.
//!
//! Solver: Levenberg–Marquardt on the left perturbation `S ← exp(ζ) S`, `ζ = (ρ, ω, σ)`
//! ([`Sim3::exp`]; σ held at 0 with `fix_scale`), central-difference Jacobians (7 columns per
//! edge: cheap at a loop's few hundred matches, and no hand-derived Sim(3) Jacobian to get
//! wrong), Huber weights recomputed each iteration. ORB-SLAM2's schedule: 5 iterations, then
//! every correspondence with `e₁ > χ²` or `e₂ > χ²` (or behind a camera) is dropped, then 10
//! more iterations (5 if none was dropped); the inliers are the correspondences with both
//! errors ≤ χ² at the end. ORB-SLAM2 gives up (returns 0 inliers) when fewer than 10
//! correspondences survive the first round; so does this.

use crate::horn::{check_problem, Sim3Problem};
use crate::{GeometryError, PinholeCamera, Result, Sim3, Vec2, Vec3};
use nalgebra::{SMatrix, SVector};

/// χ² threshold of [`optimize_sim3`] (ORB-SLAM2 `OptimizeSim3(..., th2 = 10, ...)`).
pub const SIM3_OPT_CHI2: f64 = 10.0;

/// Options of [`optimize_sim3`]. Defaults: ORB-SLAM2's loop closing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3OptOptions {
    /// χ² threshold on each normalised squared reprojection error, and the Huber width² (10).
    pub chi2: f64,
    /// Iterations before the outliers are dropped (5).
    pub first_iterations: usize,
    /// Iterations after, when some were dropped (10; 5 when none was).
    pub second_iterations: usize,
    /// Correspondences that must survive the first round (10).
    pub min_survivors: usize,
    /// Keep the scale at its initial value (stereo: SE(3) only).
    pub fix_scale: bool,
}

impl Default for Sim3OptOptions {
    fn default() -> Self {
        Self {
            chi2: SIM3_OPT_CHI2,
            first_iterations: 5,
            second_iterations: 10,
            min_survivors: 10,
            fix_scale: false,
        }
    }
}

/// The outcome of [`optimize_sim3`].
#[derive(Debug, Clone, PartialEq)]
pub struct Sim3OptResult {
    /// The refined `S_c1_c2` (the initial one when too few correspondences survived).
    pub S_c1_c2: Sim3,
    /// Inlier flag per correspondence (both errors ≤ χ² at the end).
    pub inliers: Vec<bool>,
    /// Number of inliers (0 when fewer than `min_survivors` survived the first round).
    pub n_inliers: usize,
}

type Vec7 = SVector<f64, 7>;
type Mat7 = SMatrix<f64, 7, 7>;

/// The reprojection residuals `(r₁, r₂)` of correspondence `i` under `S₁₂` (and its inverse
/// `S₂₁`); `None` when the point falls behind either camera.
fn residuals(p: &Sim3Problem, i: usize, S12: &Sim3, S21: &Sim3) -> Option<(Vec2, Vec2)> {
    let r1 = residual(p.camera1, &p.uv1[i], &S12.transform_point(&p.p_c2[i]))?;
    let r2 = residual(p.camera2, &p.uv2[i], &S21.transform_point(&p.p_c1[i]))?;
    Some((r1, r2))
}

/// Normalised squared errors `(e₁, e₂)` of correspondence `i` under `S₁₂`.
fn errors(p: &Sim3Problem, i: usize, S12: &Sim3, S21: &Sim3) -> Option<(f64, f64)> {
    residuals(p, i, S12, S21).map(|(r1, r2)| normalised(p, i, &r1, &r2))
}

fn normalised(p: &Sim3Problem, i: usize, r1: &Vec2, r2: &Vec2) -> (f64, f64) {
    (
        r1.norm_squared() / p.sigma2_1[i],
        r2.norm_squared() / p.sigma2_2[i],
    )
}

fn residual(camera: &PinholeCamera, uv: &Vec2, p_c: &Vec3) -> Option<Vec2> {
    camera.project(p_c).map(|q| uv - q)
}

/// Huber weight of a normalised squared error `e` at width² `chi2` (IRLS: ρ'(e)).
fn huber_weight(e: f64, chi2: f64) -> f64 {
    if e <= chi2 {
        1.0
    } else {
        (chi2 / e).sqrt()
    }
}

/// Robust cost ρ(e) (Huber on the normalised error, in the χ² units of `e`).
fn huber_cost(e: f64, chi2: f64) -> f64 {
    if e <= chi2 {
        e
    } else {
        2.0 * (e * chi2).sqrt() - chi2
    }
}

/// The stacked whitened residuals `[r₁/σ₁, r₂/σ₂]` of correspondence `i`.
fn whiten(p: &Sim3Problem, i: usize, r1: &Vec2, r2: &Vec2) -> SVector<f64, 4> {
    let (w1, w2) = (p.sigma2_1[i].sqrt().recip(), p.sigma2_2[i].sqrt().recip());
    SVector::<f64, 4>::new(r1.x * w1, r1.y * w1, r2.x * w2, r2.y * w2)
}

/// [`whiten`]ed residuals under `S₁₂`.
fn whitened(p: &Sim3Problem, i: usize, S12: &Sim3) -> Option<SVector<f64, 4>> {
    residuals(p, i, S12, &S12.inverse()).map(|(r1, r2)| whiten(p, i, &r1, &r2))
}

fn total_cost(p: &Sim3Problem, active: &[bool], S12: &Sim3, chi2: f64) -> f64 {
    let S21 = S12.inverse();
    (0..active.len())
        .filter(|&i| active[i])
        .map(|i| match errors(p, i, S12, &S21) {
            Some((e1, e2)) => huber_cost(e1, chi2) + huber_cost(e2, chi2),
            // Behind a camera: a large constant keeps LM from stepping there.
            None => 1e6 * chi2,
        })
        .sum()
}

/// Runs `iterations` LM iterations on the active correspondences.
fn lm(
    p: &Sim3Problem,
    active: &[bool],
    S12: &mut Sim3,
    iterations: usize,
    opts: &Sim3OptOptions,
    lambda: &mut f64,
) {
    let dof = if opts.fix_scale { 6 } else { 7 };
    const H_STEP: f64 = 1e-6;
    let mut cost = total_cost(p, active, S12, opts.chi2);
    for _ in 0..iterations {
        let S21 = S12.inverse();
        let mut H = Mat7::zeros();
        let mut g = Vec7::zeros();
        for i in (0..active.len()).filter(|&i| active[i]) {
            let Some((r1, r2)) = residuals(p, i, S12, &S21) else {
                continue;
            };
            let (e1, e2) = normalised(p, i, &r1, &r2);
            let r = whiten(p, i, &r1, &r2);
            let (w1, w2) = (huber_weight(e1, opts.chi2), huber_weight(e2, opts.chi2));
            let mut J = SMatrix::<f64, 4, 7>::zeros();
            let mut ok = true;
            for k in 0..dof {
                let mut z = Vec7::zeros();
                z[k] = H_STEP;
                let plus = whitened(p, i, &Sim3::exp(&z).compose(S12));
                z[k] = -H_STEP;
                let minus = whitened(p, i, &Sim3::exp(&z).compose(S12));
                match (plus, minus) {
                    // Jacobian of the residual x − π(·): minus that of the prediction.
                    (Some(a), Some(b)) => J.set_column(k, &((a - b) / (2.0 * H_STEP))),
                    _ => ok = false,
                }
            }
            if !ok {
                continue;
            }
            let W = SMatrix::<f64, 4, 4>::from_diagonal(&SVector::<f64, 4>::new(w1, w1, w2, w2));
            H += J.transpose() * W * J;
            g += J.transpose() * W * r;
        }
        if opts.fix_scale {
            H[(6, 6)] = 1.0;
        }
        // Try steps with a growing damping until one lowers the cost (at most 10 tries).
        let mut improved = false;
        for _ in 0..10 {
            let mut A = H;
            for k in 0..dof {
                A[(k, k)] += *lambda * H[(k, k)].max(1e-12);
            }
            let Some(chol) = A.cholesky() else {
                *lambda *= 10.0;
                continue;
            };
            // r(ζ) ≈ r + J ζ: minimise ‖r + J ζ‖²_W → (JᵀWJ) ζ = −JᵀW r.
            let mut zeta = chol.solve(&(-g));
            if opts.fix_scale {
                zeta[6] = 0.0;
            }
            let candidate = Sim3::exp(&zeta).compose(S12);
            let c = total_cost(p, active, &candidate, opts.chi2);
            if c < cost {
                *S12 = candidate;
                cost = c;
                *lambda = (*lambda / 10.0).max(1e-9);
                improved = true;
                break;
            }
            *lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
}

/// Refines `S_c1_c2` by the two-sided reprojection errors (module docs); every slice of the
/// problem must have the same length and every σ² be positive and finite.
pub fn optimize_sim3(
    problem: &Sim3Problem,
    S_c1_c2: &Sim3,
    opts: &Sim3OptOptions,
) -> Result<Sim3OptResult> {
    let n = problem.p_c1.len();
    check_problem(problem)?;
    if problem
        .sigma2_1
        .iter()
        .chain(problem.sigma2_2)
        .any(|s| !s.is_finite() || *s <= 0.0)
    {
        return Err(GeometryError::Degenerate(
            "Sim3 optimisation: a keypoint variance is not positive and finite".into(),
        ));
    }
    if !(S_c1_c2.scale.is_finite() && S_c1_c2.scale > 0.0) {
        return Err(GeometryError::NonFinite("Sim3 optimisation initial scale"));
    }
    let mut S12 = *S_c1_c2;
    let mut active = vec![true; n];
    let mut lambda = 1e-3;
    lm(
        problem,
        &active,
        &mut S12,
        opts.first_iterations,
        opts,
        &mut lambda,
    );
    let S21 = S12.inverse();
    let mut dropped = 0;
    for (i, a) in active.iter_mut().enumerate() {
        let keep = errors(problem, i, &S12, &S21)
            .is_some_and(|(e1, e2)| e1 <= opts.chi2 && e2 <= opts.chi2);
        if !keep {
            *a = false;
            dropped += 1;
        }
    }
    if n - dropped < opts.min_survivors {
        return Ok(Sim3OptResult {
            S_c1_c2: *S_c1_c2,
            inliers: vec![false; n],
            n_inliers: 0,
        });
    }
    let more = if dropped > 0 {
        opts.second_iterations
    } else {
        opts.first_iterations
    };
    lm(problem, &active, &mut S12, more, opts, &mut lambda);
    let S21 = S12.inverse();
    let inliers: Vec<bool> = (0..n)
        .map(|i| {
            active[i]
                && errors(problem, i, &S12, &S21)
                    .is_some_and(|(e1, e2)| e1 <= opts.chi2 && e2 <= opts.chi2)
        })
        .collect();
    let n_inliers = inliers.iter().filter(|&&f| f).count();
    Ok(Sim3OptResult {
        S_c1_c2: S12,
        inliers,
        n_inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::so3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A scene seen by two cameras related by a known similarity, with pixel noise, noisy
    /// depths (as triangulated points have) and a share of wrong matches.
    struct Scene {
        camera: PinholeCamera,
        S12: Sim3,
        p1: Vec<Vec3>,
        p2: Vec<Vec3>,
        uv1: Vec<Vec2>,
        uv2: Vec<Vec2>,
        sigma2: Vec<f64>,
        outlier: Vec<bool>,
    }

    fn scene(seed: u64, n: usize, outlier_share: f64, depth_noise: f64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let camera = PinholeCamera::new(700.0, 700.0, 620.0, 188.0, 1241, 376).unwrap();
        let S12 = Sim3::new(
            so3::exp(&Vec3::new(0.02, 0.15, -0.01)),
            Vec3::new(0.4, -0.05, 1.2),
            1.35,
        );
        let mut s = Scene {
            camera,
            S12,
            p1: vec![],
            p2: vec![],
            uv1: vec![],
            uv2: vec![],
            sigma2: vec![],
            outlier: vec![],
        };
        while s.p1.len() < n {
            // A true point in camera 2, 3–40 units away.
            let z: f64 = rng.random_range(3.0..40.0);
            let x2 = Vec3::new(
                rng.random_range(-0.8..0.8) * z,
                rng.random_range(-0.25..0.25) * z,
                z,
            );
            let x1 = S12.transform_point(&x2);
            let (Some(q1), Some(q2)) = (camera.project(&x1), camera.project(&x2)) else {
                continue;
            };
            if !camera.contains(&q1, 0.0) {
                continue;
            }
            let noise = |rng: &mut ChaCha8Rng| {
                Vec2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0))
            };
            let bad = rng.random::<f64>() < outlier_share;
            let uv1 = if bad {
                Vec2::new(rng.random_range(0.0..1241.0), rng.random_range(0.0..376.0))
            } else {
                q1 + noise(&mut rng)
            };
            // Triangulated points: the depth is the uncertain coordinate.
            let d1 = 1.0 + depth_noise * rng.random_range(-1.0..1.0);
            let d2 = 1.0 + depth_noise * rng.random_range(-1.0..1.0);
            s.p1.push(x1 * d1);
            s.p2.push(x2 * d2);
            s.uv1.push(uv1);
            s.uv2.push(q2 + noise(&mut rng));
            s.sigma2.push(1.0);
            s.outlier.push(bad);
        }
        s
    }

    fn problem(s: &Scene) -> Sim3Problem<'_> {
        Sim3Problem {
            camera1: &s.camera,
            camera2: &s.camera,
            p_c1: &s.p1,
            p_c2: &s.p2,
            uv1: &s.uv1,
            uv2: &s.uv2,
            sigma2_1: &s.sigma2,
            sigma2_2: &s.sigma2,
        }
    }

    fn rotation_error_deg(a: &Sim3, b: &Sim3) -> f64 {
        so3::log(&(a.rotation.transpose() * b.rotation))
            .norm()
            .to_degrees()
    }

    #[test]
    fn recovers_scale_rotation_and_flags_wrong_matches() {
        let s = scene(7, 300, 0.2, 0.05);
        // Start off by 10 % in scale, 2° in rotation and 0.3 in translation.
        let start = Sim3::new(
            s.S12.rotation * so3::exp(&Vec3::new(0.0, 0.035, 0.0)),
            s.S12.translation + Vec3::new(0.3, 0.0, -0.2),
            s.S12.scale * 1.1,
        );
        let res = optimize_sim3(&problem(&s), &start, &Sim3OptOptions::default()).unwrap();
        let rel = (res.S_c1_c2.scale / s.S12.scale - 1.0).abs();
        assert!(rel < 0.01, "scale {} vs {}", res.S_c1_c2.scale, s.S12.scale);
        assert!(rotation_error_deg(&res.S_c1_c2, &s.S12) < 0.1);
        assert!((res.S_c1_c2.translation - s.S12.translation).norm() < 0.05);
        // Every wrong match whose pixel is far from its true projection is flagged; the true
        // matches are kept.
        let true_kept = (0..300)
            .filter(|&i| !s.outlier[i] && res.inliers[i])
            .count();
        let n_true = s.outlier.iter().filter(|&&o| !o).count();
        assert!(
            true_kept as f64 > 0.95 * n_true as f64,
            "{true_kept}/{n_true}"
        );
        for i in 0..300 {
            if s.outlier[i] {
                let q = s.camera.project(&s.S12.transform_point(&s.p2[i])).unwrap();
                if (q - s.uv1[i]).norm() > 10.0 {
                    assert!(!res.inliers[i], "wrong match {i} kept");
                }
            }
        }
        assert_eq!(res.n_inliers, res.inliers.iter().filter(|&&f| f).count());
    }

    #[test]
    fn beats_horn_when_far_points_have_noisy_depths() {
        // 30 % depth noise: Horn's least squares on 3-D points is pulled by the far points;
        // the reprojection errors are not.
        let s = scene(11, 200, 0.0, 0.3);
        let horn = crate::horn::absolute_orientation(&s.p1, &s.p2, true).unwrap();
        let res = optimize_sim3(&problem(&s), &horn, &Sim3OptOptions::default()).unwrap();
        let horn_rot = rotation_error_deg(&horn, &s.S12);
        let opt_rot = rotation_error_deg(&res.S_c1_c2, &s.S12);
        let horn_scale = (horn.scale / s.S12.scale - 1.0).abs();
        let opt_scale = (res.S_c1_c2.scale / s.S12.scale - 1.0).abs();
        // Seed 11: 0.04° and 1.4 % against Horn's 0.62° and 13 %.
        assert!(
            opt_rot < horn_rot,
            "rotation {opt_rot}° vs Horn {horn_rot}°"
        );
        assert!(
            opt_scale < horn_scale,
            "scale error {opt_scale} vs Horn {horn_scale}"
        );
        assert!(opt_scale < 0.03, "scale error {opt_scale}");
        assert!(opt_rot < 0.2, "rotation error {opt_rot}°");
        // A point whose depth is 30 % off reprojects metres away in the other camera: only
        // the well-triangulated ones stay inliers of the inverse edge.
        assert!(res.n_inliers >= 20, "{} inliers", res.n_inliers);
    }

    #[test]
    fn fixed_scale_keeps_the_initial_scale() {
        let s = scene(3, 100, 0.0, 0.0);
        let start = Sim3::new(s.S12.rotation, s.S12.translation, 1.0);
        let opts = Sim3OptOptions {
            fix_scale: true,
            ..Sim3OptOptions::default()
        };
        let res = optimize_sim3(&problem(&s), &start, &opts).unwrap();
        assert_eq!(res.S_c1_c2.scale, 1.0);
    }

    #[test]
    fn too_few_survivors_give_no_inliers_and_bad_input_is_an_error() {
        let s = scene(5, 8, 0.0, 0.0);
        let res = optimize_sim3(&problem(&s), &s.S12, &Sim3OptOptions::default()).unwrap();
        assert_eq!(res.n_inliers, 0);
        assert_eq!(res.S_c1_c2, s.S12);
        let mut p = problem(&s);
        let short = &s.uv2[..3];
        p.uv2 = short;
        assert!(matches!(
            optimize_sim3(&p, &s.S12, &Sim3OptOptions::default()),
            Err(GeometryError::LengthMismatch { .. })
        ));
        let zero = vec![0.0; 8];
        let mut p = problem(&s);
        p.sigma2_1 = &zero;
        assert!(optimize_sim3(&p, &s.S12, &Sim3OptOptions::default()).is_err());
    }
}
