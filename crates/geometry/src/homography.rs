//! Homographies between two images: normalised DLT estimation and corner-error helpers.
//!
//! A homography H maps homogeneous pixels `x₂ ~ H x₁`. The direct linear transform stacks, per
//! correspondence (x, y) ↦ (u, v), the two rows
//! `[−x −y −1 0 0 0 ux uy u]` and `[0 0 0 −x −y −1 vx vy v]` of A h = 0 and takes h as the right
//! singular vector of the smallest singular value. Hartley normalisation (centroid to 0, mean
//! distance √2) is applied to both point sets first and undone afterwards:
//! `H = T₂⁻¹ Ĥ T₁`. The corner error used by HPatches-style evaluation is the mean distance of
//! the four image corners warped by the estimate and by the ground truth.

use crate::{GeometryError, Mat3, Result, Vec2};
use nalgebra::{DMatrix, Vector3};

/// Below this |w| a warped point is considered at infinity.
const MIN_W: f64 = 1e-12;

/// Applies H to a pixel; `None` if it maps to infinity.
pub fn warp_point(h: &Mat3, p: &Vec2) -> Option<Vec2> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    if q.z.abs() < MIN_W || !q.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Vec2::new(q.x / q.z, q.y / q.z))
}

/// Hartley normalisation: a similarity T with T p centred and of mean distance √2.
fn normalisation(points: &[Vec2]) -> Result<Mat3> {
    let n = points.len() as f64;
    let c = points.iter().fold(Vec2::zeros(), |a, p| a + p) / n;
    let mean_dist = points.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
    if mean_dist <= f64::EPSILON {
        return Err(GeometryError::Degenerate("all points coincide".into()));
    }
    let s = std::f64::consts::SQRT_2 / mean_dist;
    Ok(Mat3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0))
}

/// Estimates H with `dst ~ H src` from ≥ 4 correspondences (least squares if more).
/// The result is scaled so that `H[2,2] = 1` when possible.
pub fn homography_dlt(src: &[Vec2], dst: &[Vec2]) -> Result<Mat3> {
    if src.len() != dst.len() {
        return Err(GeometryError::LengthMismatch {
            what: "homography correspondences",
            a: src.len(),
            b: dst.len(),
        });
    }
    if src.len() < 4 {
        return Err(GeometryError::TooFew {
            what: "homography correspondences",
            needed: 4,
            got: src.len(),
        });
    }
    if !src
        .iter()
        .chain(dst)
        .all(|p| p.iter().all(|v| v.is_finite()))
    {
        return Err(GeometryError::NonFinite("homography correspondences"));
    }
    let t1 = normalisation(src)?;
    let t2 = normalisation(dst)?;
    let n = src.len();
    // At least 9 rows so that the SVD yields a full 9x9 V.
    let rows = (2 * n).max(9);
    let mut a = DMatrix::<f64>::zeros(rows, 9);
    for (i, (p, q)) in src.iter().zip(dst).enumerate() {
        let p = t1 * Vector3::new(p.x, p.y, 1.0);
        let q = t2 * Vector3::new(q.x, q.y, 1.0);
        let (x, y, u, v) = (p.x, p.y, q.x, q.y);
        let r0 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r1 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for k in 0..9 {
            a[(2 * i, k)] = r0[k];
            a[(2 * i + 1, k)] = r1[k];
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd
        .v_t
        .ok_or_else(|| GeometryError::Degenerate("SVD failed in homography DLT".into()))?;
    // Smallest singular value: nalgebra does not sort, so search for it.
    let (imin, _) =
        svd.singular_values
            .iter()
            .enumerate()
            .fold(
                (0, f64::INFINITY),
                |best, (i, &s)| if s < best.1 { (i, s) } else { best },
            );
    let h = v_t.row(imin);
    let hn = Mat3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let t2_inv = t2
        .try_inverse()
        .ok_or_else(|| GeometryError::Degenerate("normalisation not invertible".into()))?;
    let mut hm = t2_inv * hn * t1;
    if hm[(2, 2)].abs() > MIN_W {
        hm /= hm[(2, 2)];
    }
    if hm.determinant().abs() < MIN_W {
        return Err(GeometryError::Degenerate(
            "estimated homography is singular".into(),
        ));
    }
    Ok(hm)
}

/// Mean distance between the four image corners (0,0), (0,h−1), (w−1,0), (w−1,h−1) warped by
/// `h_est` and by `h_gt` (the HPatches homography-estimation error). `None` if a corner maps to
/// infinity under either.
pub fn corner_error(h_est: &Mat3, h_gt: &Mat3, width: u32, height: u32) -> Option<f64> {
    let (w, h) = (width as f64 - 1.0, height as f64 - 1.0);
    let corners = [
        Vec2::new(0.0, 0.0),
        Vec2::new(0.0, h),
        Vec2::new(w, 0.0),
        Vec2::new(w, h),
    ];
    let mut sum = 0.0;
    for c in &corners {
        let a = warp_point(h_est, c)?;
        let b = warp_point(h_gt, c)?;
        sum += (a - b).norm();
    }
    Some(sum / 4.0)
}

/// Checks that a homography is usable: finite and not (numerically) singular.
pub fn validate_homography(h: &Mat3) -> Result<()> {
    if !h.iter().all(|v| v.is_finite()) {
        return Err(GeometryError::NonFinite("homography"));
    }
    let scale = h.abs().max();
    if scale == 0.0 || (h / scale).determinant().abs() < 1e-12 {
        return Err(GeometryError::Degenerate(format!(
            "singular homography (det = {:.3e})",
            h.determinant()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn truth() -> Mat3 {
        Mat3::new(0.9, 0.05, 12.0, -0.04, 1.1, -7.0, 1e-4, -2e-4, 1.0)
    }

    #[test]
    fn dlt_recovers_exact_homography() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let h = truth();
        let src: Vec<Vec2> = (0..30)
            .map(|_| Vec2::new(rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)))
            .collect();
        let dst: Vec<Vec2> = src.iter().map(|p| warp_point(&h, p).unwrap()).collect();
        let est = homography_dlt(&src, &dst).unwrap();
        assert!((est - h).norm() < 1e-8, "{est}");
        assert!(corner_error(&est, &h, 640, 480).unwrap() < 1e-6);
    }

    #[test]
    fn corner_error_of_translation() {
        let id = Mat3::identity();
        let mut t = Mat3::identity();
        t[(0, 2)] = 5.0;
        assert!((corner_error(&t, &id, 320, 240).unwrap() - 5.0).abs() < 1e-12);
    }

    #[test]
    fn degenerate_inputs() {
        let p = vec![Vec2::new(1.0, 1.0); 4];
        assert!(homography_dlt(&p, &p).is_err());
        assert!(homography_dlt(&p[..3], &p[..3]).is_err());
        assert!(validate_homography(&Mat3::zeros()).is_err());
        assert!(validate_homography(&truth()).is_ok());
    }
}
