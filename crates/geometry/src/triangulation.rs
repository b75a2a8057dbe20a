//! Two-view triangulation with the checks ORB-SLAM2 applies to new map points.
//!
//! Linear (DLT): with projection matrices P₁ = K[R₁|t₁], P₂, and pixels (u, v) in each, the
//! homogeneous point X solves A X = 0 with rows `u P⁽³⁾ − P⁽¹⁾`, `v P⁽³⁾ − P⁽²⁾` per view
//! (the right singular vector of the smallest singular value). Here rows are built from
//! normalised bearing coordinates, which is equivalent and better conditioned.
//!
//! Midpoint: with camera centres c₁, c₂ and unit bearings b₁, b₂ in the world, the closest points
//! on the two rays are `c₁ + s b₁` and `c₂ + t b₂` with (s, t) solving the 2x2 normal equations;
//! the estimate is their midpoint.
//!
//! Checks: parallax cos(∠(b₁, b₂)) below a threshold (ORB-SLAM2 uses 0.9998 for new points),
//! positive depth in both cameras, and reprojection error below a χ²-based bound per view.

use crate::{GeometryError, PinholeCamera, Result, Se3, Vec2, Vec3};
use nalgebra::{Matrix3x4, Matrix4};

/// ORB-SLAM2's parallax threshold for new map points (cosine of the ray angle).
pub const DEFAULT_MAX_PARALLAX_COS: f64 = 0.9998;
/// χ² at 95 % for 2 degrees of freedom (monocular reprojection error, pixels²).
pub const CHI2_MONO_95: f64 = 5.991;

/// One view of a point: camera pose `T_c_w` and the observed pixel.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    /// The camera intrinsics.
    pub camera: &'a PinholeCamera,
    /// World-to-camera transform.
    pub T_c_w: Se3,
    /// The observed pixel.
    pub uv: Vec2,
}

fn normalised(view: &View) -> Vec2 {
    let c = view.camera;
    Vec2::new((view.uv.x - c.cx) / c.fx, (view.uv.y - c.cy) / c.fy)
}

/// Linear (DLT) triangulation from two views. Returns the point in the world frame.
pub fn triangulate_linear(a: &View, b: &View) -> Result<Vec3> {
    let mut m = Matrix4::zeros();
    for (row, view) in [a, b].iter().enumerate() {
        let p: Matrix3x4<f64> = view.T_c_w.to_matrix3x4();
        let x = normalised(view);
        let r0 = p.row(2) * x.x - p.row(0);
        let r1 = p.row(2) * x.y - p.row(1);
        m.row_mut(2 * row).copy_from(&r0);
        m.row_mut(2 * row + 1).copy_from(&r1);
    }
    let svd = m.svd(false, true);
    let v_t = svd
        .v_t
        .ok_or_else(|| GeometryError::Degenerate("SVD failed in triangulation".into()))?;
    let (imin, _) =
        svd.singular_values
            .iter()
            .enumerate()
            .fold(
                (0, f64::INFINITY),
                |best, (i, &s)| if s < best.1 { (i, s) } else { best },
            );
    let x = v_t.row(imin);
    if x[3].abs() < 1e-12 {
        return Err(GeometryError::Degenerate("point at infinity".into()));
    }
    let p = Vec3::new(x[0] / x[3], x[1] / x[3], x[2] / x[3]);
    if !p.iter().all(|v| v.is_finite()) {
        return Err(GeometryError::NonFinite("triangulated point"));
    }
    Ok(p)
}

/// Midpoint triangulation from two views. Returns the point in the world frame.
pub fn triangulate_midpoint(a: &View, b: &View) -> Result<Vec3> {
    let (c1, d1) = ray(a);
    let (c2, d2) = ray(b);
    // Minimise ‖c1 + s d1 − c2 − t d2‖²: [d1·d1 −d1·d2; d1·d2 −d2·d2][s t]ᵀ = [(c2−c1)·d1, (c2−c1)·d2].
    let w = c2 - c1;
    let (a11, a12, a22) = (d1.dot(&d1), d1.dot(&d2), d2.dot(&d2));
    let det = a11 * a22 - a12 * a12;
    if det.abs() < 1e-12 {
        return Err(GeometryError::Degenerate("parallel rays".into()));
    }
    let (b1, b2) = (w.dot(&d1), w.dot(&d2));
    let s = (b1 * a22 - b2 * a12) / det;
    let t = (b1 * a12 - b2 * a11) / det;
    Ok(((c1 + d1 * s) + (c2 + d2 * t)) * 0.5)
}

/// Camera centre and unit bearing of a view's pixel, both in the world frame.
fn ray(view: &View) -> (Vec3, Vec3) {
    let T_w_c = view.T_c_w.inverse();
    let x = normalised(view);
    let d = T_w_c.rotate(&Vec3::new(x.x, x.y, 1.0)).normalize();
    (T_w_c.translation, d)
}

/// Cosine of the parallax angle between the two viewing rays of a world point.
pub fn parallax_cos(p_w: &Vec3, T_c1_w: &Se3, T_c2_w: &Se3) -> f64 {
    let c1 = T_c1_w.inverse().translation;
    let c2 = T_c2_w.inverse().translation;
    let r1 = p_w - c1;
    let r2 = p_w - c2;
    r1.dot(&r2) / (r1.norm() * r2.norm()).max(f64::MIN_POSITIVE)
}

/// Why a triangulated point was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// The rays are too close to parallel.
    LowParallax,
    /// Behind one of the cameras.
    NegativeDepth,
    /// Reprojection error too large in one of the views.
    Reprojection,
}

/// Triangulates (linear DLT) and applies ORB-SLAM2's checks: parallax (`max_parallax_cos`),
/// positive depth in both views, squared reprojection error ≤ `chi2 · sigma²` per view
/// (`sigma2[i]` the variance of the keypoint's scale level).
pub fn triangulate_checked(
    a: &View,
    b: &View,
    max_parallax_cos: f64,
    sigma2: [f64; 2],
    chi2: f64,
) -> Result<std::result::Result<Vec3, Rejection>> {
    let (_, d1) = ray(a);
    let (_, d2) = ray(b);
    if d1.dot(&d2) > max_parallax_cos {
        return Ok(Err(Rejection::LowParallax));
    }
    let p = triangulate_linear(a, b)?;
    for (k, view) in [a, b].iter().enumerate() {
        let p_c = view.T_c_w.transform_point(&p);
        if p_c.z <= 0.0 {
            return Ok(Err(Rejection::NegativeDepth));
        }
        match view.camera.project(&p_c) {
            Some(uv) if (uv - view.uv).norm_squared() <= chi2 * sigma2[k] => {}
            _ => return Ok(Err(Rejection::Reprojection)),
        }
    }
    Ok(Ok(p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    fn setup() -> (PinholeCamera, Se3, Se3, Vec3) {
        let cam = PinholeCamera::new(718.856, 718.856, 607.1928, 185.2157, 1241, 376).unwrap();
        let T1 = Se3::identity();
        let T2 = Se3::exp(&Vector6::new(-0.8, 0.05, -0.3, 0.01, -0.05, 0.02));
        (cam, T1, T2, Vec3::new(2.0, -1.0, 15.0))
    }

    #[test]
    fn linear_and_midpoint_recover_point() {
        let (cam, T1, T2, p) = setup();
        let a = View {
            camera: &cam,
            T_c_w: T1,
            uv: cam.project(&T1.transform_point(&p)).unwrap(),
        };
        let b = View {
            camera: &cam,
            T_c_w: T2,
            uv: cam.project(&T2.transform_point(&p)).unwrap(),
        };
        assert!((triangulate_linear(&a, &b).unwrap() - p).norm() < 1e-8);
        assert!((triangulate_midpoint(&a, &b).unwrap() - p).norm() < 1e-8);
        let ok = triangulate_checked(&a, &b, DEFAULT_MAX_PARALLAX_COS, [1.0, 1.0], CHI2_MONO_95)
            .unwrap();
        assert!((ok.unwrap() - p).norm() < 1e-8);
    }

    #[test]
    fn checks_reject_bad_points() {
        let (cam, T1, _, p) = setup();
        // Same camera twice: zero parallax.
        let a = View {
            camera: &cam,
            T_c_w: T1,
            uv: cam.project(&p).unwrap(),
        };
        let r = triangulate_checked(&a, &a, DEFAULT_MAX_PARALLAX_COS, [1.0, 1.0], CHI2_MONO_95)
            .unwrap();
        assert_eq!(r, Err(Rejection::LowParallax));
        // A wrong pixel in the second view: reprojection check fails.
        let T2 = Se3::exp(&Vector6::new(-2.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        let mut uv2 = cam.project(&T2.transform_point(&p)).unwrap();
        uv2.y += 25.0;
        let b = View {
            camera: &cam,
            T_c_w: T2,
            uv: uv2,
        };
        let r = triangulate_checked(&a, &b, DEFAULT_MAX_PARALLAX_COS, [1.0, 1.0], CHI2_MONO_95)
            .unwrap();
        assert_eq!(r, Err(Rejection::Reprojection));
    }
}
