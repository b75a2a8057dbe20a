//! Pinhole camera and rectified stereo rig, with projection Jacobians.
//!
//! Pinhole: a point p_c = (x, y, z) in the camera frame (z forward, x right, y down) projects to
//! `u = fx x/z + cx`, `v = fy y/z + cy`. Its Jacobian w.r.t. p_c is
//! `∂(u,v)/∂p_c = [fx/z 0 −fx x/z²; 0 fy/z −fy y/z²]`.
//!
//! Rectified stereo rig (KITTI): the right camera sits at `+b` along the left camera's x axis,
//! same intrinsics, so it sees `u_r = u_l − fx b / z` (disparity `d = fx b / z`), same `v`.
//! The stereo observation is (u_l, v, u_r) as in ORB-SLAM2.
//!
//! Pose Jacobians use the left-multiplicative perturbation `T_c_w ← exp(δ) T_c_w`, δ = (ρ, ω):
//! `∂p_c/∂δ = [I  −[p_c]ₓ]`, and `∂p_c/∂p_w = R_c_w`.

use crate::{so3, GeometryError, Result, Se3, Vec2, Vec3};
use nalgebra::{Matrix2x3, Matrix2x6, Matrix3, Matrix3x6};
use serde::{Deserialize, Serialize};

/// Points closer than this (metres along the optical axis) are not projected.
pub const MIN_DEPTH: f64 = 1e-6;

/// A pinhole camera without distortion (rectified images).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    /// Focal length in x (pixels).
    pub fx: f64,
    /// Focal length in y (pixels).
    pub fy: f64,
    /// Principal point x (pixels).
    pub cx: f64,
    /// Principal point y (pixels).
    pub cy: f64,
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
}

impl PinholeCamera {
    /// Builds a camera, checking that the focal lengths are positive and everything is finite.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Result<Self> {
        if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) {
            return Err(GeometryError::NonFinite("camera intrinsics"));
        }
        if fx <= 0.0 || fy <= 0.0 {
            return Err(GeometryError::Degenerate(format!(
                "focal lengths must be positive (fx = {fx}, fy = {fy})"
            )));
        }
        Ok(Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        })
    }

    /// The intrinsic matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Projects a point in the camera frame; `None` behind or on the camera plane.
    pub fn project(&self, p_c: &Vec3) -> Option<Vec2> {
        if p_c.z <= MIN_DEPTH {
            return None;
        }
        let inv_z = 1.0 / p_c.z;
        Some(Vec2::new(
            self.fx * p_c.x * inv_z + self.cx,
            self.fy * p_c.y * inv_z + self.cy,
        ))
    }

    /// Back-projects pixel (u, v) at depth z into the camera frame.
    pub fn unproject(&self, uv: &Vec2, z: f64) -> Vec3 {
        Vec3::new(
            (uv.x - self.cx) / self.fx * z,
            (uv.y - self.cy) / self.fy * z,
            z,
        )
    }

    /// The unit bearing vector of pixel (u, v).
    pub fn bearing(&self, uv: &Vec2) -> Vec3 {
        self.unproject(uv, 1.0).normalize()
    }

    /// Whether a pixel lies inside the image, with a margin (pixels).
    pub fn contains(&self, uv: &Vec2, margin: f64) -> bool {
        uv.x >= margin
            && uv.y >= margin
            && uv.x < self.width as f64 - margin
            && uv.y < self.height as f64 - margin
    }

    /// Jacobian of the projection w.r.t. the point in the camera frame (2x3).
    pub fn project_jacobian(&self, p_c: &Vec3) -> Matrix2x3<f64> {
        let inv_z = 1.0 / p_c.z;
        let inv_z2 = inv_z * inv_z;
        Matrix2x3::new(
            self.fx * inv_z,
            0.0,
            -self.fx * p_c.x * inv_z2,
            0.0,
            self.fy * inv_z,
            -self.fy * p_c.y * inv_z2,
        )
    }

    /// Jacobians of `project(T_c_w p_w)` w.r.t. a left perturbation of `T_c_w` (2x6) and w.r.t.
    /// `p_w` (2x3). `None` if the point is behind the camera.
    pub fn project_jacobians_world(
        &self,
        T_c_w: &Se3,
        p_w: &Vec3,
    ) -> Option<(Vec2, Matrix2x6<f64>, Matrix2x3<f64>)> {
        let p_c = T_c_w.transform_point(p_w);
        let uv = self.project(&p_c)?;
        let j_proj = self.project_jacobian(&p_c);
        let j_pose = j_proj * point_jacobian_pose(&p_c);
        let j_point = j_proj * T_c_w.rotation;
        Some((uv, j_pose, j_point))
    }
}

/// `∂p_c/∂δ` for `p_c = exp(δ) T_c_w p_w` at δ = 0: `[I  −[p_c]ₓ]` (3x6).
pub fn point_jacobian_pose(p_c: &Vec3) -> Matrix3x6<f64> {
    let mut j = Matrix3x6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-so3::hat(p_c)));
    j
}

/// A rectified stereo pair: two identical pinhole cameras, the right one translated by
/// `baseline` metres along the left camera's x axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StereoRig {
    /// The left (reference) camera.
    pub left: PinholeCamera,
    /// Baseline in metres (> 0).
    pub baseline: f64,
}

impl StereoRig {
    /// Builds a rig, checking the baseline.
    pub fn new(left: PinholeCamera, baseline: f64) -> Result<Self> {
        if !(baseline.is_finite() && baseline > 0.0) {
            return Err(GeometryError::Degenerate(format!(
                "stereo baseline must be positive, got {baseline}"
            )));
        }
        Ok(Self { left, baseline })
    }

    /// `fx · b`: disparity times depth.
    pub fn bf(&self) -> f64 {
        self.left.fx * self.baseline
    }

    /// Depth (metres) from a disparity (pixels).
    pub fn depth_from_disparity(&self, disparity: f64) -> Option<f64> {
        (disparity > 0.0).then(|| self.bf() / disparity)
    }

    /// Stereo observation (u_l, v, u_r) of a point in the left camera frame.
    pub fn project_stereo(&self, p_c: &Vec3) -> Option<Vec3> {
        let uv = self.left.project(p_c)?;
        Some(Vec3::new(uv.x, uv.y, uv.x - self.bf() / p_c.z))
    }

    /// Jacobian of the stereo observation w.r.t. the point in the left camera frame (3x3).
    pub fn project_stereo_jacobian(&self, p_c: &Vec3) -> Matrix3<f64> {
        let j = self.left.project_jacobian(p_c);
        let inv_z2 = 1.0 / (p_c.z * p_c.z);
        let mut m = Matrix3::zeros();
        m.fixed_view_mut::<2, 3>(0, 0).copy_from(&j);
        m[(2, 0)] = j[(0, 0)];
        m[(2, 1)] = 0.0;
        m[(2, 2)] = j[(0, 2)] + self.bf() * inv_z2;
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;
    use proptest::prelude::*;

    fn kitti() -> PinholeCamera {
        PinholeCamera::new(718.856, 718.856, 607.1928, 185.2157, 1241, 376).unwrap()
    }

    proptest! {
        #[test]
        fn projection_jacobians_match_finite_differences(
            xi in proptest::array::uniform6(-0.5f64..0.5),
            px in -5.0f64..5.0, py in -2.0f64..2.0, pz in 4.0f64..40.0,
        ) {
            let cam = kitti();
            let T_c_w = Se3::exp(&Vector6::from_row_slice(&xi));
            let p_w = T_c_w.inverse().transform_point(&Vec3::new(px, py, pz));
            let (uv, j_pose, j_point) = cam.project_jacobians_world(&T_c_w, &p_w).unwrap();
            let h = 1e-6;
            for k in 0..6 {
                let mut d = Vector6::zeros();
                d[k] = h;
                let plus = cam.project(&T_c_w.retract_left(&d).transform_point(&p_w)).unwrap();
                let minus = cam.project(&T_c_w.retract_left(&(-d)).transform_point(&p_w)).unwrap();
                let num = (plus - minus) / (2.0 * h);
                prop_assert!((num - j_pose.column(k)).norm() < 1e-4 * (1.0 + num.norm()), "pose col {k}: {num} vs {}", j_pose.column(k));
            }
            for k in 0..3 {
                let mut d = Vec3::zeros();
                d[k] = h;
                let plus = cam.project(&T_c_w.transform_point(&(p_w + d))).unwrap();
                let minus = cam.project(&T_c_w.transform_point(&(p_w - d))).unwrap();
                let num = (plus - minus) / (2.0 * h);
                prop_assert!((num - j_point.column(k)).norm() < 1e-4 * (1.0 + num.norm()));
            }
            prop_assert!(uv.iter().all(|v| v.is_finite()));
        }

        #[test]
        fn stereo_jacobian_matches_finite_differences(px in -5.0f64..5.0, py in -2.0f64..2.0, pz in 2.0f64..40.0) {
            let rig = StereoRig::new(kitti(), 0.5372).unwrap();
            let p = Vec3::new(px, py, pz);
            let j = rig.project_stereo_jacobian(&p);
            let h = 1e-6;
            for k in 0..3 {
                let mut d = Vec3::zeros();
                d[k] = h;
                let num = (rig.project_stereo(&(p + d)).unwrap() - rig.project_stereo(&(p - d)).unwrap()) / (2.0 * h);
                prop_assert!((num - j.column(k)).norm() < 1e-4 * (1.0 + num.norm()));
            }
        }
    }

    #[test]
    fn unproject_inverts_project_and_disparity() {
        let cam = kitti();
        let p = Vec3::new(1.5, -0.7, 12.0);
        let uv = cam.project(&p).unwrap();
        assert!((cam.unproject(&uv, 12.0) - p).norm() < 1e-12);
        let rig = StereoRig::new(cam, 0.5372).unwrap();
        let obs = rig.project_stereo(&p).unwrap();
        let d = obs.x - obs.z;
        assert!((d - 718.856 * 0.5372 / 12.0).abs() < 1e-12);
        assert!((rig.depth_from_disparity(d).unwrap() - 12.0).abs() < 1e-12);
        assert!(cam.project(&Vec3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn rejects_bad_intrinsics() {
        assert!(PinholeCamera::new(0.0, 1.0, 0.0, 0.0, 10, 10).is_err());
        assert!(PinholeCamera::new(f64::NAN, 1.0, 0.0, 0.0, 10, 10).is_err());
        assert!(StereoRig::new(kitti(), -0.1).is_err());
    }
}
