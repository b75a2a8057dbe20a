//! SO(3): the rotation group, with exponential and logarithm maps.
//!
//! For ω ∈ ℝ³ with θ = ‖ω‖ and K = \[ω\]ₓ / θ, Rodrigues' formula gives
//! `exp(ω) = I + sin θ K + (1 − cos θ) K²`. The logarithm inverts it on θ ∈ [0, π]:
//! θ = acos((tr R − 1)/2), ω = θ/(2 sin θ) · vee(R − Rᵀ), with a series near 0 and an
//! eigen-axis extraction near π. The left Jacobian `J(ω) = I + (1−cos θ)/θ² [ω]ₓ +
//! (θ − sin θ)/θ³ [ω]ₓ²` maps twist translations of SE(3) (see [`crate::se3`]).

use crate::{Mat3, Vec3};

/// Below this rotation angle (radians) Taylor series replace the closed forms.
const SMALL_ANGLE: f64 = 1e-8;

/// The skew-symmetric matrix `[v]ₓ` with `[v]ₓ u = v × u`.
pub fn hat(v: &Vec3) -> Mat3 {
    Mat3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Inverse of [`hat`]: the vector of a skew-symmetric matrix (its antisymmetric part).
pub fn vee(m: &Mat3) -> Vec3 {
    Vec3::new(
        0.5 * (m[(2, 1)] - m[(1, 2)]),
        0.5 * (m[(0, 2)] - m[(2, 0)]),
        0.5 * (m[(1, 0)] - m[(0, 1)]),
    )
}

/// Exponential map so(3) → SO(3) (Rodrigues).
pub fn exp(omega: &Vec3) -> Mat3 {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let (a, b) = if theta < SMALL_ANGLE {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    };
    Mat3::identity() + k * a + k * k * b
}

/// Logarithm map SO(3) → so(3); the returned vector has norm in [0, π].
pub fn log(r: &Mat3) -> Vec3 {
    let cos_theta = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let theta = cos_theta.acos();
    if theta < 1e-6 {
        // R ≈ I + [ω]ₓ: first-order series, with the θ²/6 correction.
        return vee(r) * (1.0 + theta * theta / 6.0);
    }
    if std::f64::consts::PI - theta < 1e-4 {
        // Near π: R ≈ 2 a aᵀ − I, take the axis from the largest diagonal element.
        let s = (r + Mat3::identity()) * 0.5;
        let (mut best, mut idx) = (s[(0, 0)], 0);
        for i in 1..3 {
            if s[(i, i)] > best {
                best = s[(i, i)];
                idx = i;
            }
        }
        let mut axis = Vec3::new(s[(0, idx)], s[(1, idx)], s[(2, idx)]) / best.max(1e-300).sqrt();
        axis.normalize_mut();
        // Fix the sign with the antisymmetric part (which is tiny but informative).
        let w = vee(r);
        if w.dot(&axis) < 0.0 {
            axis = -axis;
        }
        return axis * theta;
    }
    vee(r) * (theta / theta.sin())
}

/// Left Jacobian of SO(3).
pub fn left_jacobian(omega: &Vec3) -> Mat3 {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let (a, b) = if theta < 1e-5 {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        (
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    Mat3::identity() + k * a + k * k * b
}

/// Inverse of the left Jacobian of SO(3).
pub fn left_jacobian_inv(omega: &Vec3) -> Mat3 {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let k = hat(omega);
    let c = if theta < 1e-5 {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        (1.0 / theta2) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    Mat3::identity() - k * 0.5 + k * k * c
}

/// Projects a near-rotation matrix onto SO(3) (closest rotation in Frobenius norm, via SVD).
pub fn orthonormalize(m: &Mat3) -> Mat3 {
    let svd = m.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => return Mat3::identity(),
    };
    let mut d = Mat3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    u * d * vt
}

/// Angle (radians, in [0, π]) of a rotation matrix.
pub fn angle(r: &Mat3) -> f64 {
    ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0).acos()
}

/// Checks that `r` is a rotation: ‖RᵀR − I‖_max ≤ tol and det R > 0.
pub fn is_rotation(r: &Mat3, tol: f64) -> bool {
    let e = r.transpose() * r - Mat3::identity();
    e.iter().all(|v| v.abs() <= tol) && r.determinant() > 0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn exp_log_round_trip(x in -3.0f64..3.0, y in -3.0f64..3.0, z in -3.0f64..3.0) {
            let w = Vec3::new(x, y, z);
            prop_assume!(w.norm() < std::f64::consts::PI - 1e-3);
            let r = exp(&w);
            prop_assert!(is_rotation(&r, 1e-12));
            let w2 = log(&r);
            prop_assert!((w - w2).norm() < 1e-9, "{w} vs {w2}");
        }

        #[test]
        fn jacobian_inverse(x in -2.0f64..2.0, y in -2.0f64..2.0, z in -2.0f64..2.0) {
            let w = Vec3::new(x, y, z);
            let e = left_jacobian(&w) * left_jacobian_inv(&w) - Mat3::identity();
            prop_assert!(e.norm() < 1e-9);
        }
    }

    #[test]
    fn log_near_pi() {
        let axis = Vec3::new(1.0, 2.0, -0.5).normalize();
        let w = axis * (std::f64::consts::PI - 1e-7);
        let w2 = log(&exp(&w));
        assert!((w - w2).norm() < 1e-5, "{w} vs {w2}");
    }

    #[test]
    fn small_angle_series_continuous() {
        let w = Vec3::new(1e-9, -2e-9, 3e-9);
        let r = exp(&w);
        assert!((log(&r) - w).norm() < 1e-15);
    }
}
