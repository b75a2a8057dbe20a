//! Umeyama alignment of two point sets (Umeyama, 1991), as used by `evo` to align trajectories.
//!
//! Given correspondences xᵢ (estimate) and yᵢ (reference), find R, t, c minimising
//! Σ‖yᵢ − (c R xᵢ + t)‖². With means μₓ, μ_y, variance σₓ² = (1/n) Σ‖xᵢ − μₓ‖² and
//! covariance Σ = (1/n) Σ (yᵢ − μ_y)(xᵢ − μₓ)ᵀ = U D Vᵀ:
//! `S = diag(1, 1, det(U)det(V) < 0 ? −1 : 1)`, `R = U S Vᵀ`, `c = tr(D S) / σₓ²`,
//! `t = μ_y − c R μₓ`. Like evo, the covariance must have rank ≥ 2 (m − 1).

use crate::{GeometryError, Mat3, Result, Sim3, Vec3};

/// Which alignment to estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlignmentKind {
    /// No alignment (identity).
    None,
    /// Rotation and translation.
    Se3,
    /// Rotation, translation and scale.
    Sim3,
    /// Only the Umeyama scale, applied about the origin (evo's `--correct_scale` without `--align`).
    Scale,
}

/// The result of an alignment: apply it to the estimate to bring it onto the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// The similarity `y ≈ c R x + t` (scale 1 for SE3; identity rotation for scale-only).
    pub transform: Sim3,
}

/// Umeyama's method. `with_scale = false` gives the SE3 solution (c = 1).
pub fn umeyama(x: &[Vec3], y: &[Vec3], with_scale: bool) -> Result<Sim3> {
    if x.len() != y.len() {
        return Err(GeometryError::LengthMismatch {
            what: "umeyama correspondences",
            a: x.len(),
            b: y.len(),
        });
    }
    let n = x.len();
    if n < 3 {
        return Err(GeometryError::TooFew {
            what: "umeyama correspondences",
            needed: 3,
            got: n,
        });
    }
    if !x
        .iter()
        .chain(y.iter())
        .all(|p| p.iter().all(|v| v.is_finite()))
    {
        return Err(GeometryError::NonFinite("umeyama input positions"));
    }
    let inv_n = 1.0 / n as f64;
    let mean_x = x.iter().fold(Vec3::zeros(), |a, p| a + p) * inv_n;
    let mean_y = y.iter().fold(Vec3::zeros(), |a, p| a + p) * inv_n;
    let sigma_x = x.iter().map(|p| (p - mean_x).norm_squared()).sum::<f64>() * inv_n;
    let mut cov = Mat3::zeros();
    for (px, py) in x.iter().zip(y) {
        cov += (py - mean_y) * (px - mean_x).transpose();
    }
    cov *= inv_n;
    let svd = cov.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => {
            return Err(GeometryError::Degenerate(
                "SVD of the covariance failed".into(),
            ))
        }
    };
    let d = svd.singular_values;
    // Numerical rank as numpy's `matrix_rank` (which evo calls): singular values above
    // σ_max · max(m, n) · ε. An absolute threshold would count rounding noise (~1e-14 for
    // collinear positions far from the origin) as rank and return an arbitrary rotation.
    let rank_tol = d.max() * 3.0 * f64::EPSILON;
    let rank = d.iter().filter(|v| **v > rank_tol).count();
    if rank < 2 {
        return Err(GeometryError::Degenerate(format!(
            "covariance rank {rank} < 2 (all positions equal or collinear?); Umeyama alignment is not possible"
        )));
    }
    let mut s = Mat3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * vt;
    let c = if with_scale {
        if sigma_x <= f64::EPSILON {
            return Err(GeometryError::Degenerate(
                "zero variance of the estimate".into(),
            ));
        }
        (Mat3::from_diagonal(&d) * s).trace() / sigma_x
    } else {
        1.0
    };
    let t = mean_y - r * mean_x * c;
    Ok(Sim3::new(r, t, c))
}

/// Alignment of estimated positions onto reference positions, of the given kind.
pub fn align_positions(kind: AlignmentKind, est: &[Vec3], reference: &[Vec3]) -> Result<Alignment> {
    let transform = match kind {
        AlignmentKind::None => Sim3::identity(),
        AlignmentKind::Se3 => umeyama(est, reference, false)?,
        AlignmentKind::Sim3 => umeyama(est, reference, true)?,
        AlignmentKind::Scale => {
            let s = umeyama(est, reference, true)?;
            Sim3::new(Mat3::identity(), Vec3::zeros(), s.scale)
        }
    };
    Ok(Alignment { transform })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::so3;
    use rand::{Rng, SeedableRng};

    #[test]
    fn recovers_known_similarity() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let truth = Sim3::new(
            so3::exp(&Vec3::new(0.3, -1.1, 0.4)),
            Vec3::new(3.0, -2.0, 0.5),
            1.7,
        );
        let x: Vec<Vec3> = (0..50)
            .map(|_| {
                Vec3::new(
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-1.0..1.0),
                )
            })
            .collect();
        let y: Vec<Vec3> = x.iter().map(|p| truth.transform_point(p)).collect();
        let est = umeyama(&x, &y, true).unwrap();
        assert!((est.scale - 1.7).abs() < 1e-10);
        assert!((est.rotation - truth.rotation).norm() < 1e-10);
        assert!((est.translation - truth.translation).norm() < 1e-9);
        let rigid = umeyama(&x, &y, false).unwrap();
        assert_eq!(rigid.scale, 1.0);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let x = vec![Vec3::new(1.0, 1.0, 1.0); 5];
        assert!(matches!(
            umeyama(&x, &x, true),
            Err(GeometryError::Degenerate(_))
        ));
        let two = vec![Vec3::zeros(), Vec3::x()];
        assert!(matches!(
            umeyama(&two, &two, true),
            Err(GeometryError::TooFew { .. })
        ));
        let mut nan = vec![Vec3::zeros(), Vec3::x(), Vec3::y()];
        nan[1].x = f64::NAN;
        assert!(matches!(
            umeyama(&nan, &nan, false),
            Err(GeometryError::NonFinite(_))
        ));
        // Collinear points far from the origin: rounding leaves ~1e-14 singular values that
        // must not count as rank (numpy's matrix_rank says 1 here, so evo refuses too).
        let line: Vec<Vec3> = (0..50)
            .map(|i| {
                let s = i as f64 * 0.731;
                Vec3::new(1000.0 + s, -2000.0 + 2.0 * s, 500.0 + 3.0 * s)
            })
            .collect();
        assert!(matches!(
            umeyama(&line, &line, false),
            Err(GeometryError::Degenerate(_))
        ));
    }
}
