//! Sim(3): similarity transforms `S = [s R  t; 0 1]` acting as `p ↦ s R p + t`.
//!
//! Used to align monocular trajectories (scale is unobservable) and for monocular loop closing.
//! The Lie-algebra vector is ζ = (ρ, ω, σ) with s = e^σ; `exp` follows Strasdat (2012): the
//! translation is `W ρ` with `W = a I + b [ω]ₓ + c [ω]ₓ²` obtained from the closed forms below.

use crate::{so3, Mat3, Se3, Vec3};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// A similarity transform.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sim3 {
    /// Rotation.
    pub rotation: Mat3,
    /// Translation.
    pub translation: Vec3,
    /// Scale factor (> 0).
    pub scale: f64,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            rotation: Mat3::identity(),
            translation: Vec3::zeros(),
            scale: 1.0,
        }
    }

    /// Builds from parts (no checks).
    pub fn new(rotation: Mat3, translation: Vec3, scale: f64) -> Self {
        Self {
            rotation,
            translation,
            scale,
        }
    }

    /// A rigid transform as a similarity of scale 1.
    pub fn from_se3(t: &Se3) -> Self {
        Self::new(t.rotation, t.translation, 1.0)
    }

    /// The rigid part (rotation, translation), dropping the scale.
    pub fn to_se3(&self) -> Se3 {
        Se3::new(self.rotation, self.translation)
    }

    /// Applies `s R p + t`.
    pub fn transform_point(&self, p: &Vec3) -> Vec3 {
        self.rotation * p * self.scale + self.translation
    }

    /// Inverse `p ↦ (1/s) Rᵀ (p − t)`.
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        let inv_s = 1.0 / self.scale;
        Self::new(rt, -(rt * self.translation) * inv_s, inv_s)
    }

    /// Composition `self ∘ other`.
    pub fn compose(&self, other: &Sim3) -> Self {
        Self::new(
            self.rotation * other.rotation,
            self.rotation * other.translation * self.scale + self.translation,
            self.scale * other.scale,
        )
    }

    /// Applies the similarity to a camera pose `T_w_c`: the rotation is composed, the camera
    /// centre is transformed by the full similarity (this is how a trajectory is aligned).
    pub fn transform_pose(&self, t_w_c: &Se3) -> Se3 {
        Se3::new(
            self.rotation * t_w_c.rotation,
            self.transform_point(&t_w_c.translation),
        )
    }

    /// Exponential map from ζ = (ρ, ω, σ).
    pub fn exp(zeta: &SVector<f64, 7>) -> Self {
        let rho = Vec3::new(zeta[0], zeta[1], zeta[2]);
        let omega = Vec3::new(zeta[3], zeta[4], zeta[5]);
        let sigma = zeta[6];
        let theta2 = omega.norm_squared();
        let theta = theta2.sqrt();
        let k = so3::hat(&omega);
        let s = sigma.exp();
        let (a, b, c);
        const EPS: f64 = 1e-6;
        if sigma.abs() < EPS {
            c = 1.0;
            if theta < EPS {
                a = 0.5;
                b = 1.0 / 6.0;
            } else {
                a = (1.0 - theta.cos()) / theta2;
                b = (theta - theta.sin()) / (theta2 * theta);
            }
        } else {
            c = (s - 1.0) / sigma;
            if theta < EPS {
                a = ((sigma - 1.0) * s + 1.0) / (sigma * sigma);
                b = (0.5 * sigma * sigma * s + s - 1.0 - sigma * s) / (sigma * sigma * sigma);
            } else {
                let (st, ct) = theta.sin_cos();
                let aa = s * st;
                let bb = s * ct;
                a = (aa * sigma + (1.0 - bb) * theta) / (theta * (sigma * sigma + theta2));
                b = (c - ((bb - 1.0) * sigma + aa * theta) / (sigma * sigma + theta2)) / theta2;
            }
        }
        let w = Mat3::identity() * c + k * a + k * k * b;
        Self::new(so3::exp(&omega), w * rho, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_and_compose() {
        let s = Sim3::new(
            so3::exp(&Vec3::new(0.1, -0.3, 0.7)),
            Vec3::new(1.0, 2.0, 3.0),
            2.5,
        );
        let p = Vec3::new(-0.4, 0.9, 5.0);
        let q = s.inverse().transform_point(&s.transform_point(&p));
        assert!((p - q).norm() < 1e-12);
        let id = s.compose(&s.inverse());
        assert!((id.scale - 1.0).abs() < 1e-12 && id.translation.norm() < 1e-12);
    }

    #[test]
    fn exp_matches_se3_at_unit_scale() {
        let zeta = SVector::<f64, 7>::from_row_slice(&[0.3, -0.2, 0.5, 0.1, 0.2, -0.3, 0.0]);
        let s = Sim3::exp(&zeta);
        let t = Se3::exp(&nalgebra::Vector6::from_row_slice(&[
            0.3, -0.2, 0.5, 0.1, 0.2, -0.3,
        ]));
        assert!((s.translation - t.translation).norm() < 1e-12);
        assert!((s.rotation - t.rotation).norm() < 1e-12);
    }

    #[test]
    fn exp_scale_is_exp_sigma() {
        let zeta = SVector::<f64, 7>::from_row_slice(&[0.3, -0.2, 0.5, 0.1, 0.2, -0.3, 0.4]);
        let s = Sim3::exp(&zeta);
        assert!((s.scale - 0.4f64.exp()).abs() < 1e-12);
        // Numerical check of the translation: integrate the one-parameter group.
        let n = 20000;
        let step = Sim3::exp(&(zeta / n as f64));
        let mut acc = Sim3::identity();
        for _ in 0..n {
            acc = acc.compose(&step);
        }
        assert!(
            (acc.translation - s.translation).norm() < 1e-6,
            "{} vs {}",
            acc.translation,
            s.translation
        );
    }
}
