//! Random homographies (SuperPoint's recipe) and image / label / keypoint warping.
//!
//! **Sampler.** Following DeTone et al. 2018 (SuperPoint, §5 and the homography sampler of its
//! reference implementations, rpautrat/SuperPoint `homographies.py` and
//! eric-yyjau/pytorch-superpoint `utils/homographies.py`; own code): in normalised coordinates
//! `[0,1]²`, start from a centred square patch of side `patch_ratio` (margin
//! `m = (1 − patch_ratio)/2`), then compose
//! 1. perspective: left/right edges moved vertically by `±δ_p`, `δ_p ~ TN(0, a_y/2)`, and the
//!    left and right edges horizontally by `δ_l, δ_r ~ TN(0, a_x/2)`;
//! 2. scaling about the patch centroid by `s ~ TN(1, a_s/2)` (one of `n_scales` candidates);
//! 3. translation by a uniform shift that keeps the patch inside the image (plus
//!    `translation_overflow` when artifacts are allowed);
//! 4. rotation about the centroid by one of `n_angles` angles in `[−θ_max, θ_max]`.
//!    Without `allow_artifacts`, candidates leaving `[0,1]²` are rejected. (`TN` = normal truncated
//!    at ±2σ.) The homography `H_in_out` maps the output image corners onto the patch corners, so the
//!    warped image is `I_out(p) = I_in(H_in_out p)`; keypoints move by `H_out_in = H_in_out⁻¹`.
//!    Pixel coordinates are `x = u (W − 1)`, `y = v (H − 1)` with pixel centres at integers.
//!
//! **Warping.** Images by bilinear interpolation, `I_out(p) = Σ w_k I_in(q_k)` over the four
//! neighbours of `q = H_in_out p`; label maps (class ids) by nearest neighbour — never
//! interpolated — with `ignore` outside the source; a validity mask is 1 where `q` falls inside
//! the source image.

use nalgebra::Vector3;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use ssp_geometry::{homography::homography_dlt, Mat3, Vec2};

use crate::error::{Result, TrainError};
use crate::rng::{truncated_normal, uniform};

/// Below this |w| a projected point is treated as at infinity.
const MIN_W: f64 = 1e-9;
/// Rejection attempts before the sampler falls back to the identity component.
const MAX_TRIES: usize = 50;

/// Parameters of the homography sampler (defaults: the SuperPoint / SSp homographic adaptation
/// recipe: scaling and perspective amplitude 0.2, patch ratio 0.85, rotation ≤ π/2, 5 scales,
/// 25 angles, artifacts allowed).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HomographyParams {
    /// Apply the perspective component.
    pub perspective: bool,
    /// Apply the scaling component.
    pub scaling: bool,
    /// Apply the rotation component.
    pub rotation: bool,
    /// Apply the translation component.
    pub translation: bool,
    /// Number of scale candidates.
    pub n_scales: usize,
    /// Number of angle candidates.
    pub n_angles: usize,
    /// Scaling amplitude `a_s`.
    pub scaling_amplitude: f64,
    /// Horizontal perspective amplitude `a_x`.
    pub perspective_amplitude_x: f64,
    /// Vertical perspective amplitude `a_y`.
    pub perspective_amplitude_y: f64,
    /// Side of the initial centred patch (fraction of the image).
    pub patch_ratio: f64,
    /// Largest rotation (radians).
    pub max_angle: f64,
    /// Allow the patch to leave the image (the warped image then has invalid borders).
    pub allow_artifacts: bool,
    /// Extra translation range when artifacts are allowed.
    pub translation_overflow: f64,
}

impl Default for HomographyParams {
    fn default() -> Self {
        Self {
            perspective: true,
            scaling: true,
            rotation: true,
            translation: true,
            n_scales: 5,
            n_angles: 25,
            scaling_amplitude: 0.2,
            perspective_amplitude_x: 0.2,
            perspective_amplitude_y: 0.2,
            patch_ratio: 0.85,
            max_angle: std::f64::consts::FRAC_PI_2,
            allow_artifacts: true,
            translation_overflow: 0.0,
        }
    }
}

impl HomographyParams {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &'static str, v: f64, reason: &str| TrainError::InvalidConfig {
            name,
            value: v.to_string(),
            reason: reason.into(),
        };
        if !(self.patch_ratio > 0.0 && self.patch_ratio <= 1.0) {
            return Err(bad("patch_ratio", self.patch_ratio, "must be in (0, 1]"));
        }
        for (n, v) in [
            ("scaling_amplitude", self.scaling_amplitude),
            ("perspective_amplitude_x", self.perspective_amplitude_x),
            ("perspective_amplitude_y", self.perspective_amplitude_y),
            ("max_angle", self.max_angle),
            ("translation_overflow", self.translation_overflow),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(n, v, "must be finite and ≥ 0"));
            }
        }
        if self.n_scales == 0 || self.n_angles == 0 {
            return Err(bad("n_scales/n_angles", 0.0, "need at least one candidate"));
        }
        Ok(())
    }
}

fn inside_unit(pts: &[Vec2; 4]) -> bool {
    pts.iter()
        .all(|p| (0.0..=1.0).contains(&p.x) && (0.0..=1.0).contains(&p.y))
}

fn centroid(pts: &[Vec2; 4]) -> Vec2 {
    pts.iter().fold(Vec2::zeros(), |a, p| a + p) / 4.0
}

/// Samples `H_in_out` in pixel coordinates for images of `width x height`.
pub fn sample_homography<R: Rng + ?Sized>(
    rng: &mut R,
    p: &HomographyParams,
    width: usize,
    height: usize,
) -> Result<Mat3> {
    let m = (1.0 - p.patch_ratio) / 2.0;
    let r = p.patch_ratio;
    // Corner order: (0,0), (0,1), (1,1), (1,0) in (u, v).
    let out = [
        Vec2::new(0.0, 0.0),
        Vec2::new(0.0, 1.0),
        Vec2::new(1.0, 1.0),
        Vec2::new(1.0, 0.0),
    ];
    let mut pts = out.map(|c| Vec2::new(m, m) + c * r);

    if p.perspective {
        let (ax, ay) = if p.allow_artifacts {
            (p.perspective_amplitude_x, p.perspective_amplitude_y)
        } else {
            (
                p.perspective_amplitude_x.min(m),
                p.perspective_amplitude_y.min(m),
            )
        };
        let dp = truncated_normal(rng, 0.0, ay / 2.0);
        let dl = truncated_normal(rng, 0.0, ax / 2.0);
        let dr = truncated_normal(rng, 0.0, ax / 2.0);
        pts[0] += Vec2::new(dl, dp);
        pts[1] += Vec2::new(dl, -dp);
        pts[2] += Vec2::new(dr, dp);
        pts[3] += Vec2::new(dr, -dp);
    }

    if p.scaling {
        let c = centroid(&pts);
        let mut cands: Vec<[Vec2; 4]> = std::iter::once(1.0)
            .chain((0..p.n_scales).map(|_| truncated_normal(rng, 1.0, p.scaling_amplitude / 2.0)))
            .map(|s| pts.map(|q| (q - c) * s + c))
            .collect();
        if !p.allow_artifacts {
            cands.retain(inside_unit);
        }
        if !cands.is_empty() {
            // Skip the identity candidate (index 0) when others exist, as the recipe does.
            let i = if cands.len() > 1 {
                rng.random_range(1..cands.len())
            } else {
                0
            };
            pts = cands[i];
        }
    }

    if p.translation {
        let min_x = pts.iter().map(|q| q.x).fold(f64::INFINITY, f64::min);
        let min_y = pts.iter().map(|q| q.y).fold(f64::INFINITY, f64::min);
        let max_x = pts.iter().map(|q| q.x).fold(f64::NEG_INFINITY, f64::max);
        let max_y = pts.iter().map(|q| q.y).fold(f64::NEG_INFINITY, f64::max);
        let o = if p.allow_artifacts {
            p.translation_overflow
        } else {
            0.0
        };
        let tx = uniform(rng, -(min_x.max(0.0)) - o, (1.0 - max_x).max(0.0) + o);
        let ty = uniform(rng, -(min_y.max(0.0)) - o, (1.0 - max_y).max(0.0) + o);
        pts = pts.map(|q| q + Vec2::new(tx, ty));
    }

    if p.rotation {
        let c = centroid(&pts);
        let n = p.n_angles;
        let mut chosen = None;
        for _ in 0..MAX_TRIES {
            let a = if n == 1 {
                0.0
            } else {
                -p.max_angle + 2.0 * p.max_angle * rng.random_range(0..n) as f64 / (n - 1) as f64
            };
            // Rotation in pixel space: account for the aspect ratio so the patch stays a
            // rigidly rotated quadrilateral in pixels.
            let (s, co) = a.sin_cos();
            let (w, h) = (width.max(2) as f64 - 1.0, height.max(2) as f64 - 1.0);
            let rot = pts.map(|q| {
                let d = Vec2::new((q.x - c.x) * w, (q.y - c.y) * h);
                let r = Vec2::new(co * d.x - s * d.y, s * d.x + co * d.y);
                Vec2::new(c.x + r.x / w, c.y + r.y / h)
            });
            if p.allow_artifacts || inside_unit(&rot) {
                chosen = Some(rot);
                break;
            }
        }
        if let Some(rot) = chosen {
            pts = rot;
        }
    }

    let (w, h) = (width.max(2) as f64 - 1.0, height.max(2) as f64 - 1.0);
    let src: Vec<Vec2> = out.iter().map(|q| Vec2::new(q.x * w, q.y * h)).collect();
    let dst: Vec<Vec2> = pts.iter().map(|q| Vec2::new(q.x * w, q.y * h)).collect();
    homography_dlt(&src, &dst).map_err(|e| TrainError::Geometry(e.to_string()))
}

/// Applies `h` to a point; `None` at infinity.
pub fn apply(h: &Mat3, x: f64, y: f64) -> Option<(f64, f64)> {
    let q = h * Vector3::new(x, y, 1.0);
    if q.z.abs() < MIN_W || !q.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some((q.x / q.z, q.y / q.z))
}

/// Inverse of a homography, or an error when it is singular.
pub fn invert(h: &Mat3) -> Result<Mat3> {
    h.try_inverse()
        .ok_or_else(|| TrainError::Geometry("singular homography".into()))
}

/// Tolerance (px) of the image bounds in [`bilinear`]: a warp that is the identity up to
/// rounding (e.g. `x · (1 + 1e-16)` on the last column) must not invalidate the border pixels.
const EDGE_EPS_PX: f64 = 1e-6;

/// Bilinear sample of a row-major `w x h` image at `(x, y)`; `None` outside `[0, w−1]×[0, h−1]`
/// (widened by [`EDGE_EPS_PX`], then clamped).
pub fn bilinear(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> Option<f32> {
    let (xm, ym) = ((w - 1) as f64, (h - 1) as f64);
    if !(x >= -EDGE_EPS_PX && y >= -EDGE_EPS_PX && x <= xm + EDGE_EPS_PX && y <= ym + EDGE_EPS_PX) {
        return None;
    }
    let (x, y) = (x.clamp(0.0, xm), y.clamp(0.0, ym));
    let x0 = (x.floor() as usize).min(w - 1);
    let y0 = (y.floor() as usize).min(h - 1);
    let x1 = (x0 + 1).min(w - 1);
    let y1 = (y0 + 1).min(h - 1);
    let fx = (x - x0 as f64) as f32;
    let fy = (y - y0 as f64) as f32;
    let a = img[y0 * w + x0] * (1.0 - fx) + img[y0 * w + x1] * fx;
    let b = img[y1 * w + x0] * (1.0 - fx) + img[y1 * w + x1] * fx;
    Some(a * (1.0 - fy) + b * fy)
}

/// Warps a `w x h` image: `out(p) = in(H_in_out p)` (bilinear); returns the image (0 outside)
/// and the validity mask.
pub fn warp_image(img: &[f32], w: usize, h: usize, H_in_out: &Mat3) -> (Vec<f32>, Vec<u8>) {
    let mut out = vec![0.0f32; w * h];
    let mut valid = vec![0u8; w * h];
    out.par_chunks_mut(w)
        .zip(valid.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (row, vrow))| {
            for x in 0..w {
                if let Some((sx, sy)) = apply(H_in_out, x as f64, y as f64) {
                    if let Some(v) = bilinear(img, w, h, sx, sy) {
                        row[x] = v;
                        vrow[x] = 1;
                    }
                }
            }
        });
    (out, valid)
}

/// Warps a `w x h` label map by nearest neighbour (class ids are never interpolated);
/// pixels whose source falls outside get `ignore`.
pub fn warp_labels(labels: &[u8], w: usize, h: usize, H_in_out: &Mat3, ignore: u8) -> Vec<u8> {
    let mut out = vec![ignore; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            if let Some((sx, sy)) = apply(H_in_out, x as f64, y as f64) {
                let (rx, ry) = (sx.round(), sy.round());
                if rx >= 0.0 && ry >= 0.0 && rx <= (w - 1) as f64 && ry <= (h - 1) as f64 {
                    *o = labels[ry as usize * w + rx as usize];
                }
            }
        }
    });
    out
}

/// Moves keypoints by `H_out_in` and keeps those inside `[margin, w−1−margin]×[…]`.
pub fn warp_keypoints(
    kps: &[(f32, f32)],
    H_out_in: &Mat3,
    w: usize,
    h: usize,
    margin: f64,
) -> Vec<(f32, f32)> {
    kps.iter()
        .filter_map(|&(x, y)| apply(H_out_in, f64::from(x), f64::from(y)))
        .filter(|&(x, y)| {
            x >= margin
                && y >= margin
                && x <= (w - 1) as f64 - margin
                && y <= (h - 1) as f64 - margin
        })
        .map(|(x, y)| (x as f32, y as f32))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream_rng;

    #[test]
    fn identity_params_give_identity() {
        let p = HomographyParams {
            perspective: false,
            scaling: false,
            rotation: false,
            translation: false,
            patch_ratio: 1.0,
            ..Default::default()
        };
        let h = sample_homography(&mut stream_rng(0, 0), &p, 160, 120).unwrap();
        assert!((h / h[(2, 2)] - Mat3::identity()).abs().max() < 1e-9);
        // Warping by it keeps every pixel, the last row and column included.
        let img: Vec<f32> = (0..160 * 120).map(|i| (i % 97) as f32).collect();
        let (out, valid) = warp_image(&img, 160, 120, &h);
        assert!(valid.iter().all(|&m| m == 1));
        let err = out
            .iter()
            .zip(&img)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(err < 1e-3, "{err}");
    }

    #[test]
    fn no_artifacts_keeps_corners_inside() {
        let p = HomographyParams {
            allow_artifacts: false,
            ..Default::default()
        };
        let mut r = stream_rng(3, 0);
        for _ in 0..200 {
            let h = sample_homography(&mut r, &p, 160, 120).unwrap();
            for (x, y) in [(0.0, 0.0), (159.0, 0.0), (0.0, 119.0), (159.0, 119.0)] {
                let (u, v) = apply(&h, x, y).unwrap();
                assert!((-1e-6..=159.0 + 1e-6).contains(&u), "{u}");
                assert!((-1e-6..=119.0 + 1e-6).contains(&v), "{v}");
            }
        }
    }

    #[test]
    fn pure_rotation_is_bounded_by_max_angle() {
        let p = HomographyParams {
            perspective: false,
            scaling: false,
            translation: false,
            patch_ratio: 0.5,
            max_angle: 0.3,
            ..Default::default()
        };
        let mut r = stream_rng(5, 0);
        for _ in 0..50 {
            let h = sample_homography(&mut r, &p, 100, 100).unwrap();
            let (x0, y0) = apply(&h, 0.0, 0.0).unwrap();
            let (x1, y1) = apply(&h, 99.0, 0.0).unwrap();
            let ang = (y1 - y0).atan2(x1 - x0);
            assert!(ang.abs() <= 0.3 + 1e-6, "{ang}");
            // Side length scaled by the patch ratio.
            let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
            assert!((len - 49.5).abs() < 1e-6, "{len}");
        }
    }

    #[test]
    fn labels_keep_class_ids_and_image_is_bilinear() {
        let (w, h) = (16usize, 12usize);
        // A label map with ids 0..5 in vertical bands and an image ramp x.
        let labels: Vec<u8> = (0..w * h).map(|i| ((i % w) / 3) as u8).collect();
        let img: Vec<f32> = (0..w * h).map(|i| (i % w) as f32).collect();
        // Half-pixel shift plus rotation: interpolating ids would create non-integers/new ids.
        let a: f64 = 0.2;
        let H = Mat3::new(
            a.cos(),
            -a.sin(),
            0.5,
            a.sin(),
            a.cos(),
            0.25,
            0.0,
            0.0,
            1.0,
        );
        let wl = warp_labels(&labels, w, h, &H, 11);
        assert!(wl.iter().all(|&c| c <= 5 || c == 11));
        let (wi, valid) = warp_image(&img, w, h, &H);
        for y in 0..h {
            for x in 0..w {
                if let Some((sx, sy)) = apply(&H, x as f64, y as f64) {
                    if valid[y * w + x] == 1 {
                        assert!((f64::from(wi[y * w + x]) - sx).abs() < 1e-4);
                        let want = labels[sy.round() as usize * w + sx.round() as usize];
                        assert_eq!(wl[y * w + x], want);
                    }
                }
            }
        }
        assert!(valid.contains(&0));
    }

    #[test]
    fn keypoints_follow_the_image() {
        // A single bright pixel moves where H_out_in sends it.
        let (w, h) = (40usize, 30usize);
        let mut img = vec![0.0f32; w * h];
        img[10 * w + 12] = 1.0;
        let H_out_in = Mat3::new(1.0, 0.0, 5.0, 0.0, 1.0, 3.0, 0.0, 0.0, 1.0);
        let H_in_out = invert(&H_out_in).unwrap();
        let (wi, _) = warp_image(&img, w, h, &H_in_out);
        let k = warp_keypoints(&[(12.0, 10.0)], &H_out_in, w, h, 0.0);
        assert_eq!(k, vec![(17.0, 13.0)]);
        assert!((wi[13 * w + 17] - 1.0).abs() < 1e-6);
    }
}
