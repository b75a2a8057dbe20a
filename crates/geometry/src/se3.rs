//! SE(3): rigid-body transforms `T = [R t; 0 1]` acting as `p ↦ R p + t`.
//!
//! The twist ξ = (ρ, ω) ∈ ℝ⁶ (translation part first) maps to
//! `exp(ξ) = [exp(ω)  J(ω) ρ; 0 1]` with `J` the left Jacobian of SO(3), and `log` inverts it.
//! Updates in optimisation are left-multiplicative: `T ← exp(δ) · T`.
//!
//! [`orthonormal`] re-projects the rotation of a transform onto SO(3) (the closest rotation in
//! Frobenius norm, [`so3::orthonormalize`]): products of many poses accumulate rounding, which
//! slowly takes `R` off the group.

use crate::{so3, GeometryError, Mat3, Mat4, Result, Vec3};
use nalgebra::{Matrix3x4, UnitQuaternion, Vector6};
use serde::{Deserialize, Serialize};

/// A rigid transform. `T_a_b` maps points of frame `b` into frame `a`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Se3 {
    /// Rotation matrix (orthonormal, det = +1).
    pub rotation: Mat3,
    /// Translation vector.
    pub translation: Vec3,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: Mat3::identity(),
            translation: Vec3::zeros(),
        }
    }

    /// Builds from a rotation matrix and a translation, without checks.
    pub fn new(rotation: Mat3, translation: Vec3) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// Builds from a rotation matrix that is checked to be a rotation within `tol`
    /// (max-abs of RᵀR − I) and re-orthonormalised.
    pub fn try_from_rt(rotation: Mat3, translation: Vec3, tol: f64) -> Result<Self> {
        if !rotation
            .iter()
            .chain(translation.iter())
            .all(|v| v.is_finite())
        {
            return Err(GeometryError::NonFinite("pose"));
        }
        if !so3::is_rotation(&rotation, tol) {
            let e = (rotation.transpose() * rotation - Mat3::identity())
                .abs()
                .max();
            return Err(GeometryError::NotRotation(format!(
                "max |RᵀR − I| = {e:.3e}, det = {:.6}",
                rotation.determinant()
            )));
        }
        Ok(Self::new(so3::orthonormalize(&rotation), translation))
    }

    /// Builds from a unit quaternion and a translation.
    pub fn from_quaternion(q: &UnitQuaternion<f64>, translation: Vec3) -> Self {
        Self::new(q.to_rotation_matrix().into_inner(), translation)
    }

    /// The rotation as a unit quaternion.
    pub fn quaternion(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_matrix(&self.rotation)
    }

    /// The inverse transform `T⁻¹ = [Rᵀ −Rᵀt; 0 1]`.
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        Self::new(rt, -(rt * self.translation))
    }

    /// Composition `self ∘ other` (apply `other` first).
    pub fn compose(&self, other: &Se3) -> Self {
        Self::new(
            self.rotation * other.rotation,
            self.rotation * other.translation + self.translation,
        )
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }

    /// Applies only the rotation to a vector.
    pub fn rotate(&self, v: &Vec3) -> Vec3 {
        self.rotation * v
    }

    /// The 4x4 homogeneous matrix.
    pub fn to_matrix(&self) -> Mat4 {
        let mut m = Mat4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// The top 3x4 block `[R | t]` (the KITTI poses file row).
    pub fn to_matrix3x4(&self) -> Matrix3x4<f64> {
        let mut m = Matrix3x4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// Reads the top 3x4 block of a homogeneous matrix (no checks).
    pub fn from_matrix(m: &Mat4) -> Self {
        Self::new(
            m.fixed_view::<3, 3>(0, 0).into_owned(),
            m.fixed_view::<3, 1>(0, 3).into_owned(),
        )
    }

    /// Exponential map from a twist ξ = (ρ, ω).
    pub fn exp(xi: &Vector6<f64>) -> Self {
        let rho = Vec3::new(xi[0], xi[1], xi[2]);
        let omega = Vec3::new(xi[3], xi[4], xi[5]);
        Self::new(so3::exp(&omega), so3::left_jacobian(&omega) * rho)
    }

    /// Logarithm map to a twist ξ = (ρ, ω).
    pub fn log(&self) -> Vector6<f64> {
        let omega = so3::log(&self.rotation);
        let rho = so3::left_jacobian_inv(&omega) * self.translation;
        Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z)
    }

    /// Left-multiplicative update `exp(δ) · T`.
    pub fn retract_left(&self, delta: &Vector6<f64>) -> Self {
        Self::exp(delta).compose(self)
    }

    /// Rotation angle in radians.
    pub fn rotation_angle(&self) -> f64 {
        so3::angle(&self.rotation)
    }

    /// The 6x6 adjoint `Ad_T` with `T exp(ξ) T⁻¹ = exp(Ad_T ξ)` for ξ = (ρ, ω).
    pub fn adjoint(&self) -> nalgebra::Matrix6<f64> {
        let mut a = nalgebra::Matrix6::zeros();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        a.fixed_view_mut::<3, 3>(3, 3).copy_from(&self.rotation);
        a.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(so3::hat(&self.translation) * self.rotation));
        a
    }
}

/// Re-orthonormalises the rotation of `T` ([`so3::orthonormalize`]), keeping its translation:
/// products of poses accumulate rounding.
pub fn orthonormal(T: Se3) -> Se3 {
    Se3::new(so3::orthonormalize(&T.rotation), T.translation)
}

impl std::ops::Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        self.compose(&rhs)
    }
}

impl std::ops::Mul<&Se3> for &Se3 {
    type Output = Se3;
    fn mul(self, rhs: &Se3) -> Se3 {
        self.compose(rhs)
    }
}

impl std::ops::Mul<Vec3> for &Se3 {
    type Output = Vec3;
    fn mul(self, rhs: Vec3) -> Vec3 {
        self.transform_point(&rhs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn twist() -> impl Strategy<Value = Vector6<f64>> {
        proptest::array::uniform6(-2.0f64..2.0).prop_map(|a| Vector6::from_row_slice(&a))
    }

    proptest! {
        #[test]
        fn exp_log_round_trip(xi in twist()) {
            prop_assume!(Vec3::new(xi[3], xi[4], xi[5]).norm() < 3.0);
            let t = Se3::exp(&xi);
            let xi2 = t.log();
            prop_assert!((xi - xi2).norm() < 1e-8, "{xi} vs {xi2}");
        }

        #[test]
        fn inverse_composes_to_identity(xi in twist()) {
            let t = Se3::exp(&xi);
            let e = (t * t.inverse()).to_matrix() - Mat4::identity();
            prop_assert!(e.norm() < 1e-12);
        }

        #[test]
        fn adjoint_property(xi in twist(), d in twist()) {
            let t = Se3::exp(&xi);
            let small = d * 0.1;
            let lhs = t * Se3::exp(&small) * t.inverse();
            let rhs = Se3::exp(&(t.adjoint() * small));
            prop_assert!((lhs.to_matrix() - rhs.to_matrix()).norm() < 1e-9);
        }
    }

    #[test]
    fn rejects_non_rotation() {
        let mut r = Mat3::identity();
        r[(0, 0)] = 1.1;
        assert!(matches!(
            Se3::try_from_rt(r, Vec3::zeros(), 1e-6),
            Err(GeometryError::NotRotation(_))
        ));
        assert!(matches!(
            Se3::try_from_rt(Mat3::identity(), Vec3::new(f64::NAN, 0.0, 0.0), 1e-6),
            Err(GeometryError::NonFinite(_))
        ));
    }
}
