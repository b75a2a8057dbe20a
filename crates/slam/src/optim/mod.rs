//! Non-linear least squares for the SLAM back end.
//!
//! Every observation of a 3-D point `p_w` by a camera with pose `T_c_w` (world → camera) has a
//! residual `r = h(T_c_w p_w) − z`, where `h` is the pinhole projection `(u, v)` for a
//! monocular observation or the rectified stereo projection `(u_l, v, u_r = u_l − fx·b/z)` for a
//! stereo one (ORB-SLAM2's convention). Its squared Mahalanobis norm is `χ² = rᵀ Ω r` with
//! `Ω = σ⁻² I`, `σ² = s^(2·octave)` the variance of the keypoint's pyramid level (ORB-SLAM2's
//! `mvInvLevelSigma2`). Robustness comes from the Huber kernel of [`robust::Huber`].
//!
//! Poses are updated left-multiplicatively, `T_c_w ← exp(δ) T_c_w` with `δ = (ρ, ω)`, so the
//! Jacobians are `∂r/∂δ = ∂h/∂p_c · [I  −[p_c]ₓ]` and `∂r/∂p_w = ∂h/∂p_c · R_c_w`.
//!
//! - [`ba`]: Levenberg–Marquardt bundle adjustment over poses and points, Schur complement on
//!   the points and a faer dense Cholesky (LLT) on the reduced camera system.
//! - [`pose`]: pose-only optimisation for tracking (ORB-SLAM2's `PoseOptimization`).
//! - [`pose_graph`]: the Sim(3)/SE(3) pose graph and ORB-SLAM2's essential graph.
//! - [`sparse`]: faer's sparse Cholesky for the large systems (global BA and essential graph
//!   of long sequences), where the dense ones would take gigabytes.
//! - `synthetic` (cargo feature `testing`, and the unit tests): synthetic bundle-adjustment
//!   problems and the KITTI rig, fixtures for tests and benchmarks.

pub mod ba;
pub mod pose;
pub mod pose_graph;
pub mod robust;
pub mod sparse;
#[cfg(any(test, feature = "testing"))]
pub mod synthetic;

pub use ba::{
    bundle_adjust, bundle_adjust_abortable, BaObservation, BaOptions, BaProblem, BaReport,
};
pub use pose::{optimize_pose, PoseObservation, PoseOptOptions, PoseOptResult};
pub use robust::Huber;

use nalgebra::{Matrix3, Matrix3x6, Vector3};
use ssp_geometry::camera::{point_jacobian_pose, MIN_DEPTH};
use ssp_geometry::{Se3, StereoRig, Vec2, Vec3};

/// χ² of a 2-dof residual at 95 % (ORB-SLAM2: monocular edges).
pub const CHI2_MONO: f64 = 5.991;
/// χ² of a 3-dof residual at 95 % (ORB-SLAM2: stereo edges).
pub const CHI2_STEREO: f64 = 7.815;

/// What a camera measured of a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Measurement {
    /// A left-image keypoint `(u, v)` without a right match.
    Mono(Vec2),
    /// A stereo keypoint `(u_l, v, u_r)`.
    Stereo(Vec3),
}

impl Measurement {
    /// Degrees of freedom of the residual (2 or 3).
    pub fn dof(&self) -> usize {
        match self {
            Measurement::Mono(_) => 2,
            Measurement::Stereo(_) => 3,
        }
    }

    /// The 95 % χ² threshold of this kind of observation (ORB-SLAM2).
    pub fn chi2_threshold(&self) -> f64 {
        match self {
            Measurement::Mono(_) => CHI2_MONO,
            Measurement::Stereo(_) => CHI2_STEREO,
        }
    }

    /// The Huber kernel ORB-SLAM2 uses for this kind: `δ = √χ²₉₅`.
    pub fn huber(&self) -> Huber {
        Huber::new(self.chi2_threshold().sqrt())
    }
}

/// A residual and its Jacobians, padded to three rows (the third row is zero for mono).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Linearization {
    /// `h(T p) − z` (third entry 0 for mono).
    pub residual: Vector3<f64>,
    /// `∂r/∂δ` (3x6).
    pub j_pose: Matrix3x6<f64>,
    /// `∂r/∂p_w` (3x3).
    pub j_point: Matrix3<f64>,
}

/// The residual `h(T_c_w p_w) − z`, padded to 3 rows; `None` if the point is not in front of
/// the camera.
pub(crate) fn residual(
    rig: &StereoRig,
    T_c_w: &Se3,
    p_w: &Vec3,
    z: &Measurement,
) -> Option<Vector3<f64>> {
    let p_c = T_c_w.transform_point(p_w);
    if p_c.z <= MIN_DEPTH {
        return None;
    }
    match z {
        Measurement::Mono(uv) => {
            let h = rig.left.project(&p_c)?;
            Some(Vector3::new(h.x - uv.x, h.y - uv.y, 0.0))
        }
        Measurement::Stereo(s) => Some(rig.project_stereo(&p_c)? - s),
    }
}

/// Residual and analytic Jacobians; `None` if the point is not in front of the camera.
pub(crate) fn linearize(
    rig: &StereoRig,
    T_c_w: &Se3,
    p_w: &Vec3,
    z: &Measurement,
) -> Option<Linearization> {
    let p_c = T_c_w.transform_point(p_w);
    if p_c.z <= MIN_DEPTH {
        return None;
    }
    let (residual, j_c) = match z {
        Measurement::Mono(uv) => {
            let h = rig.left.project(&p_c)?;
            let j2 = rig.left.project_jacobian(&p_c);
            let mut j = Matrix3::zeros();
            j.fixed_view_mut::<2, 3>(0, 0).copy_from(&j2);
            (Vector3::new(h.x - uv.x, h.y - uv.y, 0.0), j)
        }
        Measurement::Stereo(s) => (
            rig.project_stereo(&p_c)? - s,
            rig.project_stereo_jacobian(&p_c),
        ),
    };
    Some(Linearization {
        residual,
        j_pose: j_c * point_jacobian_pose(&p_c),
        j_point: j_c * T_c_w.rotation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;
    use ssp_geometry::PinholeCamera;

    fn rig() -> StereoRig {
        let cam = PinholeCamera::new(718.856, 718.856, 607.19, 185.22, 1241, 376).unwrap();
        StereoRig::new(cam, 0.5372).unwrap()
    }

    /// Central finite differences of the residual against the analytic Jacobians.
    fn check_jacobians(z: Measurement) {
        let rig = rig();
        let T_c_w = Se3::exp(&Vector6::new(0.3, -0.2, 0.5, 0.05, -0.1, 0.02));
        let p_w = Vec3::new(1.5, -0.7, 9.0);
        let lin = linearize(&rig, &T_c_w, &p_w, &z).unwrap();
        let r0 = residual(&rig, &T_c_w, &p_w, &z).unwrap();
        assert!((lin.residual - r0).norm() < 1e-12);
        let eps = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = eps;
            let rp = residual(&rig, &T_c_w.retract_left(&d), &p_w, &z).unwrap();
            let rm = residual(&rig, &T_c_w.retract_left(&(-d)), &p_w, &z).unwrap();
            let fd = (rp - rm) / (2.0 * eps);
            let an = lin.j_pose.column(k);
            assert!(
                (fd - an).norm() < 1e-4 * (1.0 + an.norm()),
                "pose column {k}: fd {fd:?} analytic {an:?}"
            );
        }
        for k in 0..3 {
            let mut d = Vec3::zeros();
            d[k] = eps;
            let rp = residual(&rig, &T_c_w, &(p_w + d), &z).unwrap();
            let rm = residual(&rig, &T_c_w, &(p_w - d), &z).unwrap();
            let fd = (rp - rm) / (2.0 * eps);
            let an = lin.j_point.column(k);
            assert!(
                (fd - an).norm() < 1e-4 * (1.0 + an.norm()),
                "point column {k}: fd {fd:?} analytic {an:?}"
            );
        }
    }

    #[test]
    fn mono_jacobians_match_finite_differences() {
        check_jacobians(Measurement::Mono(Vec2::new(700.0, 150.0)));
    }

    #[test]
    fn stereo_jacobians_match_finite_differences() {
        check_jacobians(Measurement::Stereo(Vec3::new(700.0, 150.0, 660.0)));
    }

    #[test]
    fn behind_camera_is_rejected() {
        let rig = rig();
        let z = Measurement::Mono(Vec2::new(0.0, 0.0));
        assert!(linearize(&rig, &Se3::identity(), &Vec3::new(0.0, 0.0, -1.0), &z).is_none());
    }
}
