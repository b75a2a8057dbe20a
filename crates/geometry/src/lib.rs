//! # ssp-geometry
//!
//! Small fixed-size geometry for the ssp-slam workspace: rigid and similarity transforms
//! ([`Se3`], [`Sim3`]) with their exponential and logarithm maps, pinhole and rectified stereo
//! cameras with projection Jacobians, Umeyama alignment, triangulation, and homographies.
//!
//! Naming follows the frame convention `T_a_b`: the pose of frame `b` expressed in frame `a`,
//! so that `p_a = T_a_b * p_b`. No I/O, no threads, no tch/OpenCV.
#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod align;
pub mod camera;
pub mod error;
pub mod homography;
pub mod horn;
pub mod pnp;
pub mod se3;
pub mod sim3;
pub mod sim3_opt;
pub mod so3;
pub mod triangulation;
pub mod two_view;

pub use align::{umeyama, Alignment, AlignmentKind};
pub use camera::{PinholeCamera, StereoRig};
pub use error::{GeometryError, Result};
pub use se3::{orthonormal, Se3};
pub use sim3::Sim3;

/// 3-vector of f64.
pub type Vec3 = nalgebra::Vector3<f64>;
/// 2-vector of f64.
pub type Vec2 = nalgebra::Vector2<f64>;
/// 3x3 matrix of f64.
pub type Mat3 = nalgebra::Matrix3<f64>;
/// 4x4 matrix of f64.
pub type Mat4 = nalgebra::Matrix4<f64>;
