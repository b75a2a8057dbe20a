//! Photometric augmentation (SuperPoint's recipe) and keypoint → cell labels.
//!
//! Parameters of rpautrat/SuperPoint `magic-point_shapes.yaml` / pytorch-superpoint
//! `photometric_augmentation` (grey levels rescaled from [0, 255] to [0, 1]); each primitive is
//! applied with probability [`PhotometricParams::prob`] in a random order:
//! * brightness: `I + δ`, `δ ~ U(−75, 75)/255`;
//! * contrast: `(I − Ī) k + Ī`, `k ~ U(0.3, 1.8)`;
//! * Gaussian noise: `I + n`, `n ~ N(0, σ²)`, `σ ~ U(0, 15)/255`;
//! * speckle (salt and pepper): a fraction `p ~ U(0, 0.0035)` of pixels set to 0 or 1;
//! * shade: `I (1 − t m)`, `m` a blurred random ellipse mask, `t ~ U(−0.5, 0.8)`, blur kernel
//!   `~ U(50, 100)` px at 240x320 (scaled with the image);
//! * motion blur: the mean along a random direction over a kernel of `k ≤ 7` px.
//!   The result is clipped to [0, 1].
//!
//! **Cell labels** (SuperPoint Eq. 1): the image is cut into 8x8 cells; a cell with a keypoint at
//! pixel `(x, y)` (rounded) has class `(y mod 8)·8 + (x mod 8)` ∈ 0..63, a cell without one the
//! dustbin class 64. With several keypoints in a cell one is chosen at random (as the reference
//! does by adding noise before the arg-max). A cell is valid (counted in the loss) only when all
//! its pixels are valid in the warped image.

use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::raster::{gaussian_blur, Canvas};
use crate::rng::{normal, uniform};

/// Cell side (SuperPoint's 8x8 cells).
pub const CELL: usize = 8;
/// Dustbin class of a cell with no keypoint.
pub const DUSTBIN: i64 = (CELL * CELL) as i64;
/// Reference image height for the shade kernel size.
const SHADE_REFERENCE_HEIGHT: f64 = 240.0;

/// Photometric augmentation parameters (defaults: SuperPoint's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhotometricParams {
    /// Enable.
    pub enable: bool,
    /// Probability of each primitive.
    pub prob: f64,
    /// Largest brightness change (in [0, 1] units).
    pub brightness: f64,
    /// Contrast factor range.
    pub contrast: (f64, f64),
    /// Largest Gaussian noise σ.
    pub noise_std: f64,
    /// Largest speckle fraction.
    pub speckle: f64,
    /// Shade transparency range.
    pub shade: (f64, f64),
    /// Shade kernel size range at 240 px height.
    pub shade_kernel: (f64, f64),
    /// Largest motion-blur kernel (pixels).
    pub motion_blur: usize,
}

impl Default for PhotometricParams {
    fn default() -> Self {
        Self {
            enable: true,
            prob: 0.5,
            brightness: 75.0 / 255.0,
            contrast: (0.3, 1.8),
            noise_std: 15.0 / 255.0,
            speckle: 0.0035,
            shade: (-0.5, 0.8),
            shade_kernel: (50.0, 100.0),
            motion_blur: 7,
        }
    }
}

/// Applies the photometric augmentation in place.
pub fn photometric<R: Rng + ?Sized>(rng: &mut R, img: &mut Canvas, p: &PhotometricParams) {
    if !p.enable {
        return;
    }
    let mut order: Vec<usize> = (0..6).collect();
    order.shuffle(rng);
    for op in order {
        if rng.random::<f64>() >= p.prob {
            continue;
        }
        match op {
            0 => {
                let d = uniform(rng, -p.brightness, p.brightness) as f32;
                img.data.iter_mut().for_each(|v| *v += d);
            }
            1 => {
                let k = uniform(rng, p.contrast.0, p.contrast.1) as f32;
                let m = img.mean();
                img.data.iter_mut().for_each(|v| *v = (*v - m) * k + m);
            }
            2 => {
                let s = uniform(rng, 0.0, p.noise_std);
                img.data
                    .iter_mut()
                    .for_each(|v| *v += (s * normal(rng)) as f32);
            }
            3 => {
                let f = uniform(rng, 0.0, p.speckle);
                for v in img.data.iter_mut() {
                    let u: f64 = rng.random();
                    if u < f / 2.0 {
                        *v = 0.0;
                    } else if u < f {
                        *v = 1.0;
                    }
                }
            }
            4 => shade(rng, img, p),
            _ => motion_blur(rng, img, p.motion_blur),
        }
    }
    img.data.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
}

fn shade<R: Rng + ?Sized>(rng: &mut R, img: &mut Canvas, p: &PhotometricParams) {
    let (w, h) = (img.w, img.h);
    let scale = h as f64 / SHADE_REFERENCE_HEIGHT;
    let mut mask = Canvas::new(w, h, 0.0);
    let n = rng.random_range(1..=3);
    let dim = w.min(h) as f64;
    for _ in 0..n {
        let c = (uniform(rng, 0.0, w as f64), uniform(rng, 0.0, h as f64));
        let a = uniform(rng, dim * 0.1, dim * 0.4);
        let b = uniform(rng, dim * 0.1, dim * 0.4);
        mask.fill_ellipse(c, a, b, uniform(rng, 0.0, std::f64::consts::PI), 1.0);
    }
    let k = uniform(rng, p.shade_kernel.0, p.shade_kernel.1) * scale;
    let m = gaussian_blur(&mask.data, w, h, k / 6.0);
    let t = uniform(rng, p.shade.0, p.shade.1) as f32;
    for (v, m) in img.data.iter_mut().zip(m) {
        *v *= 1.0 - t * m;
    }
}

fn motion_blur<R: Rng + ?Sized>(rng: &mut R, img: &mut Canvas, max_kernel: usize) {
    if max_kernel < 3 {
        return;
    }
    let k = rng.random_range(1..=max_kernel.div_ceil(2)) * 2 - 1;
    if k < 3 {
        return;
    }
    let a = uniform(rng, 0.0, std::f64::consts::PI);
    let (dx, dy) = (a.cos(), a.sin());
    let (w, h) = (img.w, img.h);
    let src = img.data.clone();
    let r = (k / 2) as isize;
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            let mut n = 0.0;
            for t in -r..=r {
                let sx = (x as f64 + t as f64 * dx).clamp(0.0, (w - 1) as f64);
                let sy = (y as f64 + t as f64 * dy).clamp(0.0, (h - 1) as f64);
                if let Some(v) = crate::warp::bilinear(&src, w, h, sx, sy) {
                    acc += v;
                    n += 1.0;
                }
            }
            if n > 0.0 {
                img.data[y * w + x] = acc / n;
            }
        }
    }
}

/// Cell labels (`hc x wc`, row-major) of keypoints in a `w x h` image (`w`, `h` multiples of 8).
pub fn cell_labels<R: Rng + ?Sized>(
    rng: &mut R,
    kps: &[(f32, f32)],
    w: usize,
    h: usize,
) -> Vec<i64> {
    let (wc, hc) = (w / CELL, h / CELL);
    let mut cands: Vec<Vec<i64>> = vec![Vec::new(); wc * hc];
    for &(x, y) in kps {
        let (xr, yr) = (x.round(), y.round());
        if xr < 0.0 || yr < 0.0 {
            continue;
        }
        let (xi, yi) = (xr as usize, yr as usize);
        if xi >= wc * CELL || yi >= hc * CELL {
            continue;
        }
        let c = (yi / CELL) * wc + xi / CELL;
        cands[c].push(((yi % CELL) * CELL + xi % CELL) as i64);
    }
    cands
        .into_iter()
        .map(|c| match c.len() {
            0 => DUSTBIN,
            1 => c[0],
            n => c[rng.random_range(0..n)],
        })
        .collect()
}

/// Cell validity (`hc x wc`, 1.0 or 0.0): a cell is valid when all its pixels are.
pub fn cell_valid(valid: &[u8], w: usize, h: usize) -> Vec<f32> {
    let (wc, hc) = (w / CELL, h / CELL);
    let mut out = vec![1.0f32; wc * hc];
    for y in 0..hc * CELL {
        for x in 0..wc * CELL {
            if valid[y * w + x] == 0 {
                out[(y / CELL) * wc + x / CELL] = 0.0;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream_rng;

    #[test]
    fn cell_labels_place_keypoints_and_dustbin() {
        let mut r = stream_rng(0, 0);
        // 16x16 image = 2x2 cells; keypoint at (9, 2) -> cell (0, 1), offset 2*8+1 = 17.
        let l = cell_labels(&mut r, &[(9.2, 1.9), (3.0, 12.0)], 16, 16);
        assert_eq!(l, vec![DUSTBIN, 17, 4 * 8 + 3, DUSTBIN]);
    }

    #[test]
    fn cell_valid_needs_all_pixels() {
        let mut v = vec![1u8; 16 * 8];
        v[3 * 16 + 12] = 0;
        assert_eq!(cell_valid(&v, 16, 8), vec![1.0, 0.0]);
    }

    #[test]
    fn photometric_keeps_range_and_changes_image() {
        let mut r = stream_rng(4, 0);
        let mut c = Canvas::new(32, 24, 0.5);
        c.data[100] = 0.9;
        let before = c.clone();
        let p = PhotometricParams {
            prob: 1.0,
            ..Default::default()
        };
        photometric(&mut r, &mut c, &p);
        assert!(c.data.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_ne!(c, before);
    }
}
