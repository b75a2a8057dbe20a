//! The OpenCV steps of the HPatches protocol, where OpenCV is the reference implementation:
//! grey conversion and area resize of the preprocessing, brute-force cross-checked matching
//! (`cv::BFMatcher(NORM_L2 | NORM_HAMMING, crossCheck = true)`) and `cv::findHomography` with
//! RANSAC and the defaults Python's `cv2.findHomography(src, dst, cv2.RANSAC)` uses
//! (reprojection threshold 3 px, 2000 iterations, confidence 0.995).
//!
//! Preprocessing of an image of `W x H`: `s = max(240 / H, 320 / W)`, grey, crop the rows
//! `[0, ⌊240 / s⌋)` and columns `[0, ⌊320 / s⌋)`, `cv::resize(INTER_AREA)` to 320x240 (for the
//! paper's size; any `HEIGHTxWIDTH` likewise). Grey is `cv::cvtColor(RGB2GRAY)` (0.299 R +
//! 0.587 G + 0.114 B) or, with `repo_grey`, what the reference does to `cv2.imread`'s BGR data
//! (`cvtColor(RGB2GRAY)` on BGR, i.e. 0.299 B + 0.587 G + 0.114 R).

use std::path::Path;

use image::RgbImage;
use opencv::core::{self, DMatch, Mat, Point2f, Rect, Size, Vec3b, Vector};
use opencv::prelude::*;
use opencv::{calib3d, features2d, imgproc};
use ssp_geometry::{Mat3, Vec2};

use super::metrics::DescriptorRows;
use super::Resize;
use crate::{EvalError, Result};

/// RANSAC reprojection threshold of `cv2.findHomography`'s default, pixels.
pub const RANSAC_THRESHOLD_PX: f64 = 3.0;
/// RANSAC iterations of OpenCV's default.
pub const RANSAC_MAX_ITERS: i32 = 2000;
/// RANSAC confidence of OpenCV's default.
pub const RANSAC_CONFIDENCE: f64 = 0.995;
/// Correspondences needed by a homography.
pub const MIN_HOMOGRAPHY_MATCHES: usize = 4;

fn cv_err(path: &Path, e: opencv::Error) -> EvalError {
    EvalError::Hpatches {
        path: path.to_path_buf(),
        message: format!("OpenCV: {e}"),
    }
}

/// A preprocessed grey image and the scale applied to it.
#[derive(Debug, Clone, PartialEq)]
pub struct Prepared {
    /// Row-major 8-bit grey.
    pub grey: Vec<u8>,
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// `s` (1 without resize).
    pub scale: f64,
}

/// Grey conversion, crop and resize of one image (`path` only names it in errors).
pub fn prepare(rgb: &RgbImage, resize: Resize, repo_grey: bool, path: &Path) -> Result<Prepared> {
    let (w, h) = (rgb.width() as i32, rgb.height() as i32);
    let src =
        Mat::new_rows_cols_with_bytes::<Vec3b>(h, w, rgb.as_raw()).map_err(|e| cv_err(path, e))?;
    let code = if repo_grey {
        imgproc::COLOR_BGR2GRAY
    } else {
        imgproc::COLOR_RGB2GRAY
    };
    let mut grey = Mat::default();
    imgproc::cvt_color(&src, &mut grey, code, 0).map_err(|e| cv_err(path, e))?;
    let (out, scale) = match resize {
        Resize::None => (grey, 1.0),
        Resize::To { width, height } => {
            let s = (height as f64 / f64::from(h)).max(width as f64 / f64::from(w));
            let ch = ((height as f64 / s) as i32).clamp(1, h);
            let cw = ((width as f64 / s) as i32).clamp(1, w);
            let roi = Mat::roi(&grey, Rect::new(0, 0, cw, ch)).map_err(|e| cv_err(path, e))?;
            let mut dst = Mat::default();
            imgproc::resize(
                &roi,
                &mut dst,
                Size::new(width as i32, height as i32),
                0.0,
                0.0,
                imgproc::INTER_AREA,
            )
            .map_err(|e| cv_err(path, e))?;
            (dst, s)
        }
    };
    let out = if out.is_continuous() {
        out
    } else {
        out.try_clone().map_err(|e| cv_err(path, e))?
    };
    let bytes = out.data_bytes().map_err(|e| cv_err(path, e))?.to_vec();
    Ok(Prepared {
        width: out.cols() as usize,
        height: out.rows() as usize,
        grey: bytes,
        scale,
    })
}

/// `H' = diag(s₂, s₂, 1) H diag(1 / s₁, 1 / s₁, 1)`.
pub fn scale_homography(h: &Mat3, s1: f64, s2: f64) -> Mat3 {
    Mat3::new(s2, 0.0, 0.0, 0.0, s2, 0.0, 0.0, 0.0, 1.0)
        * h
        * Mat3::new(1.0 / s1, 0.0, 0.0, 0.0, 1.0 / s1, 0.0, 0.0, 0.0, 1.0)
}

fn rows_mat(d: &DescriptorRows, path: &Path) -> Result<Mat> {
    let n = d.len() as i32;
    let m = match d {
        DescriptorRows::Float { dim, data } => {
            Mat::new_rows_cols_with_data(n, *dim as i32, &data[..d.len() * dim])
                .and_then(|m| m.try_clone())
        }
        DescriptorRows::Binary { bytes, data } => {
            Mat::new_rows_cols_with_data(n, *bytes as i32, &data[..d.len() * bytes])
                .and_then(|m| m.try_clone())
        }
    };
    m.map_err(|e| cv_err(path, e))
}

/// Brute-force matches of `d1` (queries) against `d2` with cross-check, in query order, as
/// `(i, j)`. Empty when either side is empty; an error when the kinds or lengths differ.
pub fn bf_cross_check(
    d1: &DescriptorRows,
    d2: &DescriptorRows,
    path: &Path,
) -> Result<Vec<(usize, usize)>> {
    if d1.is_binary() != d2.is_binary() || d1.dim() != d2.dim() {
        return Err(EvalError::Hpatches {
            path: path.to_path_buf(),
            message: format!(
                "descriptors cannot be compared ({} x {} vs {} x {})",
                if d1.is_binary() { "binary" } else { "float" },
                d1.dim(),
                if d2.is_binary() { "binary" } else { "float" },
                d2.dim()
            ),
        });
    }
    if d1.is_empty() || d2.is_empty() {
        return Ok(Vec::new());
    }
    let norm = if d1.is_binary() {
        core::NORM_HAMMING
    } else {
        core::NORM_L2
    };
    let matcher = features2d::BFMatcher::new(norm, true).map_err(|e| cv_err(path, e))?;
    let (q, t) = (rows_mat(d1, path)?, rows_mat(d2, path)?);
    let mut matches: Vector<DMatch> = Vector::new();
    matcher
        .train_match(&q, &t, &mut matches, &core::no_array())
        .map_err(|e| cv_err(path, e))?;
    Ok(matches
        .iter()
        .filter(|m| m.query_idx >= 0 && m.train_idx >= 0)
        .map(|m| (m.query_idx as usize, m.train_idx as usize))
        .collect())
}

/// `cv::findHomography(src, dst, RANSAC)` with OpenCV's defaults: the estimate (`dst ~ H src`)
/// and the inlier mask, `None` with fewer than 4 correspondences or when OpenCV finds none.
pub fn ransac_homography(
    src: &[Vec2],
    dst: &[Vec2],
    path: &Path,
) -> Result<Option<(Mat3, Vec<bool>)>> {
    if src.len() < MIN_HOMOGRAPHY_MATCHES || src.len() != dst.len() {
        return Ok(None);
    }
    let to_cv = |v: &[Vec2]| -> Vector<Point2f> {
        v.iter()
            .map(|p| Point2f::new(p.x as f32, p.y as f32))
            .collect()
    };
    let (s, d) = (to_cv(src), to_cv(dst));
    let mut mask = Mat::default();
    let h = match calib3d::find_homography_ext(
        &s,
        &d,
        calib3d::RANSAC,
        RANSAC_THRESHOLD_PX,
        &mut mask,
        RANSAC_MAX_ITERS,
        RANSAC_CONFIDENCE,
    ) {
        Ok(h) => h,
        // OpenCV raises on degenerate input (all points collinear, ...): no estimate.
        Err(_) => return Ok(None),
    };
    if h.rows() != 3 || h.cols() != 3 {
        return Ok(None);
    }
    let mut hm = Mat3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            hm[(r, c)] = *h
                .at_2d::<f64>(r as i32, c as i32)
                .map_err(|e| cv_err(path, e))?;
        }
    }
    if !hm.iter().all(|v| v.is_finite()) {
        return Ok(None);
    }
    let mask_bytes = if mask.is_continuous() {
        mask.data_bytes().map_err(|e| cv_err(path, e))?.to_vec()
    } else {
        mask.try_clone()
            .and_then(|m| m.data_bytes().map(<[u8]>::to_vec))
            .map_err(|e| cv_err(path, e))?
    };
    let inliers: Vec<bool> = if mask_bytes.len() == src.len() {
        mask_bytes.iter().map(|&b| b != 0).collect()
    } else {
        vec![false; src.len()]
    };
    Ok(Some((hm, inliers)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn preprocessing_crops_the_top_left_and_scales_h() {
        // 768 x 1024 (W x H, like v_churchill): s = max(240/1024, 320/768) = 5/12; crop 576 rows.
        let img = RgbImage::from_fn(768, 1024, |x, y| {
            let v = if y < 576 { (x % 256) as u8 } else { 255 };
            Rgb([v, v, v])
        });
        let p = prepare(&img, super::super::PAPER_SIZE, false, Path::new("t")).unwrap();
        assert_eq!((p.width, p.height), (320, 240));
        assert!((p.scale - 5.0 / 12.0).abs() < 1e-12);
        // The white rows below 576 were cropped away: no pixel is 255 in the last row.
        assert!(p.grey[239 * 320..].iter().all(|&v| v < 255));
        let none = prepare(&img, Resize::None, false, Path::new("t")).unwrap();
        assert_eq!((none.width, none.height, none.scale), (768, 1024, 1.0));
        let h = Mat3::new(1.0, 0.0, 12.0, 0.0, 1.0, -24.0, 0.0, 0.0, 1.0);
        let hs = scale_homography(&h, p.scale, p.scale);
        assert!((hs[(0, 2)] - 5.0).abs() < 1e-12 && (hs[(1, 2)] + 10.0).abs() < 1e-12);
    }

    #[test]
    fn grey_conversions() {
        let img = RgbImage::from_pixel(4, 4, Rgb([200, 100, 0]));
        let g = prepare(&img, Resize::None, false, Path::new("t")).unwrap();
        let r = prepare(&img, Resize::None, true, Path::new("t")).unwrap();
        // 0.299*200 + 0.587*100 = 118.5 -> 118 or 119 (OpenCV fixed point); BGR-as-RGB:
        // 0.114*200 + 0.587*100 = 81.5.
        assert!((i32::from(g.grey[0]) - 119).abs() <= 1, "{}", g.grey[0]);
        assert!((i32::from(r.grey[0]) - 82).abs() <= 1, "{}", r.grey[0]);
    }

    #[test]
    fn matching_and_ransac_on_a_known_homography() {
        let d1 = DescriptorRows::Float {
            dim: 2,
            data: vec![1.0, 0.0, 0.0, 1.0, 0.7, 0.7],
        };
        let d2 = DescriptorRows::Float {
            dim: 2,
            data: vec![0.0, 1.0, 1.0, 0.05],
        };
        let m = bf_cross_check(&d1, &d2, Path::new("t")).unwrap();
        assert_eq!(m, vec![(0, 1), (1, 0)]);
        let b = DescriptorRows::Binary {
            bytes: 1,
            data: vec![1],
        };
        assert!(bf_cross_check(&d1, &b, Path::new("t")).is_err());
        let empty = DescriptorRows::Float {
            dim: 2,
            data: vec![],
        };
        assert!(bf_cross_check(&d1, &empty, Path::new("t"))
            .unwrap()
            .is_empty());

        let h = Mat3::new(1.1, 0.05, 7.0, -0.04, 0.95, -3.0, 1e-4, 2e-4, 1.0);
        let src: Vec<Vec2> = (0..60)
            .map(|i| Vec2::new(f64::from(i * 37 % 300) + 5.0, f64::from(i * 53 % 220) + 7.0))
            .collect();
        let mut dst: Vec<Vec2> = src
            .iter()
            .map(|p| ssp_geometry::homography::warp_point(&h, p).unwrap())
            .collect();
        // Ten gross outliers.
        for d in dst.iter_mut().take(10) {
            *d += Vec2::new(40.0, -30.0);
        }
        let (he, inl) = ransac_homography(&src, &dst, Path::new("t"))
            .unwrap()
            .unwrap();
        assert_eq!(inl.iter().filter(|&&b| b).count(), 50);
        assert!(inl[..10].iter().all(|&b| !b));
        let err = super::super::metrics::corner_error(&he, &h, 320, 240).unwrap();
        assert!(err < 1e-2, "{err}");
        assert!(ransac_homography(&src[..3], &dst[..3], Path::new("t"))
            .unwrap()
            .is_none());
    }
    /// Mean absolute grey difference between preprocessed image k and preprocessed image 1
    /// sampled at `w(H⁻¹, p)`, over the pixels whose preimage is inside image 1.
    fn warp_residual(p1: &Prepared, pk: &Prepared, h: &Mat3) -> f64 {
        let hi = h.try_inverse().unwrap();
        let (mut sum, mut n) = (0.0, 0usize);
        for y in (0..pk.height).step_by(3) {
            for x in (0..pk.width).step_by(3) {
                let q = ssp_geometry::homography::warp_point(&hi, &Vec2::new(x as f64, y as f64))
                    .unwrap();
                let (u, v) = (q.x.round(), q.y.round());
                if u < 0.0 || v < 0.0 || u >= p1.width as f64 || v >= p1.height as f64 {
                    continue;
                }
                let a = f64::from(p1.grey[v as usize * p1.width + u as usize]);
                let b = f64::from(pk.grey[y * pk.width + x]);
                sum += (a - b).abs();
                n += 1;
            }
        }
        sum / n.max(1) as f64
    }

    #[test]
    fn scaled_ground_truth_aligns_real_preprocessed_images() {
        for dir in ["hpatches/v_churchill", "oxford/v_graf"] {
            let Some(seq_dir) = ssp_testdata::shared(dir) else {
                return;
            };
            let seq = ssp_datasets::hpatches::read_sequence(&seq_dir).unwrap();
            let load = |k: usize| {
                let rgb = ssp_datasets::image_io::load_rgb(seq.image(k).unwrap()).unwrap();
                prepare(&rgb, super::super::PAPER_SIZE, false, Path::new(dir)).unwrap()
            };
            let (p1, p2) = (load(1), load(2));
            let h = seq.homography(2).unwrap();
            let good = warp_residual(&p1, &p2, &scale_homography(h, p1.scale, p2.scale));
            let wrong = warp_residual(&p1, &p2, h);
            let none = warp_residual(&p1, &p2, &Mat3::identity());
            // The scaled ground truth explains image 2 far better than the unscaled one or no
            // motion at all (residual from sampling, interpolation and lighting only).
            assert!(
                good < 0.6 * wrong && good < 0.6 * none,
                "{dir}: {good} {wrong} {none}"
            );
        }
    }
}
