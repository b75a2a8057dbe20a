//! Running an extractor on a rescaled copy of the image ([`ScaledInput`]).
//!
//! The network's cost grows with the pixel count, so detecting on the image scaled by a factor
//! `s` costs about `s²` of the full-size pass (`ssp run --input-scale`).
//!
//! - **Reduction**, `s ∈ (0, 1)`: an area average. Output pixel `(x, y)` is the mean of the
//!   input over the square `[x/s, (x+1)/s) × [y/s, (y+1)/s)`, each input pixel weighted by the
//!   fraction of it that the square covers (separable; exact 2x2 means for `s = ½`).
//! - **Enlargement**, `s ∈ (1, MAX_INPUT_SCALE]`: bilinear interpolation with the pixel
//!   centres aligned, output pixel `x_s` sampling the input at `(x_s + ½)/s_x − ½` (clamped to
//!   the image). On a small image (the KITTI raw sample is 416x128) the network's 8-pixel
//!   cells are few; at scale `s` each cell covers `8/s` input pixels, so up to `s²` times the
//!   keypoints, for about `s²` times the network's cost ([`auto_input_scale`] chooses `s`).
//!
//! The scaled size is `(⌊W·s⌋, ⌊H·s⌋)` with the factors `s_x = W_s / W`, `s_y = H_s / H`
//! actually obtained.
//!
//! Keypoints come back in the coordinates of the full image. With pixel centres at integers,
//! a position `x_s` in the scaled image covers `[x_s − ½, x_s + ½] / s_x` of the input, so
//! `x = (x_s + ½) / s_x − ½` (and the same for `y`). Descriptors and scores are unchanged; a
//! semantic label map is brought back to the full size by nearest neighbour.
//!
//! After a reduction the positions are only as precise as the reduced image's pixels (`1/s`
//! input pixels): the keypoints keep octave 0, so SLAM weighs them as full-resolution
//! detections (docs/RESULTS.md measures what that costs on the `kitti00` render).

use super::{Extractor, Features, GrayImage, LabelMap};
use crate::error::{FeatureError, Result};

/// The largest input scale accepted (an enlargement beyond it adds pixels, not detail).
pub const MAX_INPUT_SCALE: f32 = 4.0;

/// The image area below which [`auto_input_scale`] enlarges: 320x240, the size the networks
/// were trained at (Magic Leap's sp-v1 and our models).
pub const AUTO_MIN_PIXELS: usize = 320 * 240;

/// The area [`auto_input_scale`] enlarges a small image to: KITTI odometry's 1241x376, the
/// size at which `ssp run`'s defaults (detection thresholds, keypoint budget, SLAM thresholds)
/// were set and measured.
pub const AUTO_TARGET_PIXELS: usize = 1241 * 376;

/// The input scale `ssp run --input-scale auto` uses for a `width x height` image: 1 when the
/// image has at least [`AUTO_MIN_PIXELS`]; else the smallest integer `s` in `2..=4` with
/// `s² · W · H ≥` [`AUTO_TARGET_PIXELS`] (4 when none is). KITTI odometry (1241x376) and the
/// demo (620x188) stay at 1; the KITTI raw sample (416x128, 53 248 pixels, a KITTI image
/// reduced 3x) gets 3, back to KITTI's own size for the network.
///
/// Measured there, monocular, threaded (docs/RESULTS.md, "Monocular SLAM"), Sim3 ATE at scale
/// 1 / 2 / 3 / 4: sp-v1 never initialised / 21.8 m (72 frames not initialised) / 0.16 m /
/// 0.18 m; `sp` 11.6 / 0.87 / 0.59 / 0.54 m; `ssp` 10.6 / 1.62 / 1.38 / 1.03 m; ORB 1.81 m.
/// At scale 1 the 8-pixel cells leave 90–340 keypoints; at 2 sp-v1 keeps only 163–230 at its
/// threshold and the initialiser never finds 100 matches with enough parallax.
pub fn auto_input_scale(width: usize, height: usize) -> f32 {
    let area = width.saturating_mul(height) as f64;
    if area >= AUTO_MIN_PIXELS as f64 {
        return 1.0;
    }
    let mut s = 2.0f32;
    while s < MAX_INPUT_SCALE && area * f64::from(s * s) < AUTO_TARGET_PIXELS as f64 {
        s += 1.0;
    }
    s
}

/// An extractor run on the image scaled by `scale` (see the module doc).
pub struct ScaledInput {
    inner: Box<dyn Extractor>,
    scale: f32,
}

impl std::fmt::Debug for ScaledInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScaledInput")
            .field("inner", &self.inner.name())
            .field("scale", &self.scale)
            .finish()
    }
}

impl ScaledInput {
    /// Wraps `inner`; `scale` must be in `(0, MAX_INPUT_SCALE]`.
    pub fn new(inner: Box<dyn Extractor>, scale: f32) -> Result<Self> {
        check_scale(scale)?;
        Ok(Self { inner, scale })
    }

    /// The scale factor.
    pub fn scale(&self) -> f32 {
        self.scale
    }
}

/// Checks that `scale` is in `(0, MAX_INPUT_SCALE]`.
pub fn check_scale(scale: f32) -> Result<()> {
    if scale.is_finite() && scale > 0.0 && scale <= MAX_INPUT_SCALE {
        Ok(())
    } else {
        Err(FeatureError::InvalidConfig {
            name: "input_scale",
            value: scale.to_string(),
            reason: format!(
                "must be in (0, {MAX_INPUT_SCALE}] (1 = the image as it is, below 1 reduced, \
                 above 1 enlarged)"
            ),
        })
    }
}

/// Source-pixel weights of each output pixel along one axis: `(first index, weights)`, the
/// weights summing to 1 (see the module doc).
fn area_weights(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let step = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let (a, b) = (o as f64 * step, ((o + 1) as f64 * step).min(n_in as f64));
            let first = a.floor() as usize;
            let last = (b.ceil() as usize).min(n_in).max(first + 1);
            let w: Vec<f32> = (first..last)
                .map(|i| {
                    let cover = (b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0);
                    (cover / (b - a)) as f32
                })
                .collect();
            (first, w)
        })
        .collect()
}

/// The area-averaged reduction of `image` to `width x height` (each at most the input's).
pub fn reduce(image: &GrayImage, width: usize, height: usize) -> Result<GrayImage> {
    let (w, h) = (image.width(), image.height());
    if width == 0 || height == 0 || width > w || height > h {
        return Err(FeatureError::InvalidConfig {
            name: "reduced size",
            value: format!("{width}x{height}"),
            reason: format!("must be between 1x1 and the image's {w}x{h}"),
        });
    }
    let src = image.data();
    let cols = area_weights(w, width);
    let rows = area_weights(h, height);
    // Horizontal pass: h x width.
    let mut tmp = vec![0.0f32; h * width];
    for y in 0..h {
        let line = &src[y * w..(y + 1) * w];
        for (x, (first, wts)) in cols.iter().enumerate() {
            tmp[y * width + x] = wts.iter().zip(&line[*first..]).map(|(a, b)| a * b).sum();
        }
    }
    // Vertical pass.
    let mut out = vec![0.0f32; height * width];
    for (y, (first, wts)) in rows.iter().enumerate() {
        let row = &mut out[y * width..(y + 1) * width];
        for (k, wt) in wts.iter().enumerate() {
            let line = &tmp[(first + k) * width..(first + k + 1) * width];
            row.iter_mut().zip(line).for_each(|(o, v)| *o += wt * v);
        }
    }
    GrayImage::new(width, height, out)
}

/// Bilinear taps of each output pixel along one axis, centres aligned: `(i0, i1, t)` with the
/// sample `(1 − t)·v[i0] + t·v[i1]` (see the module doc).
fn bilinear_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let step = n_in as f64 / n_out as f64;
    let last = n_in.saturating_sub(1) as f64;
    (0..n_out)
        .map(|o| {
            let x = ((o as f64 + 0.5) * step - 0.5).clamp(0.0, last);
            let i0 = x.floor() as usize;
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (x - i0 as f64) as f32)
        })
        .collect()
}

/// The bilinear enlargement of `image` to `width x height` (each at least the input's).
pub fn enlarge(image: &GrayImage, width: usize, height: usize) -> Result<GrayImage> {
    let (w, h) = (image.width(), image.height());
    if width < w || height < h || w == 0 || h == 0 {
        return Err(FeatureError::InvalidConfig {
            name: "enlarged size",
            value: format!("{width}x{height}"),
            reason: format!("must be at least the image's {w}x{h}"),
        });
    }
    let src = image.data();
    let cols = bilinear_taps(w, width);
    let rows = bilinear_taps(h, height);
    let mut tmp = vec![0.0f32; h * width];
    for y in 0..h {
        let line = &src[y * w..(y + 1) * w];
        for (x, &(i0, i1, t)) in cols.iter().enumerate() {
            tmp[y * width + x] = (1.0 - t) * line[i0] + t * line[i1];
        }
    }
    let mut out = vec![0.0f32; height * width];
    for (y, &(i0, i1, t)) in rows.iter().enumerate() {
        let (a, b) = (
            &tmp[i0 * width..(i0 + 1) * width],
            &tmp[i1 * width..(i1 + 1) * width],
        );
        for (o, (va, vb)) in out[y * width..(y + 1) * width]
            .iter_mut()
            .zip(a.iter().zip(b))
        {
            *o = (1.0 - t) * va + t * vb;
        }
    }
    GrayImage::new(width, height, out)
}

/// `labels` brought to `width x height` by nearest neighbour.
fn enlarge_labels(labels: &LabelMap, width: usize, height: usize) -> LabelMap {
    let (sw, sh) = (labels.width.max(1), labels.height.max(1));
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        let sy = ((y * sh) / height.max(1)).min(sh - 1);
        for x in 0..width {
            let sx = ((x * sw) / width.max(1)).min(sw - 1);
            out.push(labels.labels.get(sy * sw + sx).copied().unwrap_or(0));
        }
    }
    LabelMap {
        width,
        height,
        labels: out,
        class_names: labels.class_names.clone(),
    }
}

impl Extractor for ScaledInput {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn descriptor_kind(&self) -> super::DescriptorKind {
        self.inner.descriptor_kind()
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features> {
        if self.scale == 1.0 {
            return self.inner.extract(image);
        }
        let (w, h) = (image.width(), image.height());
        let ws = ((w as f64 * f64::from(self.scale)).floor() as usize).max(1);
        let hs = ((h as f64 * f64::from(self.scale)).floor() as usize).max(1);
        let scaled = if self.scale < 1.0 {
            reduce(image, ws, hs)?
        } else {
            enlarge(image, ws, hs)?
        };
        let mut f = self.inner.extract(&scaled)?;
        let (sx, sy) = (ws as f32 / w as f32, hs as f32 / h as f32);
        for k in &mut f.keypoints {
            k.x = (k.x + 0.5) / sx - 0.5;
            k.y = (k.y + 0.5) / sy - 0.5;
        }
        f.labels = f.labels.map(|l| enlarge_labels(&l, w, h));
        f.width = w;
        f.height = h;
        Ok(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::{Descriptors, Keypoint};

    /// Reports one keypoint at the brightest pixel of the image it is given.
    struct Brightest;

    impl Extractor for Brightest {
        fn name(&self) -> &str {
            "brightest"
        }
        fn descriptor_kind(&self) -> crate::types::DescriptorKind {
            crate::types::DescriptorKind::Float
        }
        fn extract(&mut self, image: &GrayImage) -> Result<Features> {
            let (i, _) = image
                .data()
                .iter()
                .enumerate()
                .fold((0, f32::MIN), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
            let labels = LabelMap {
                width: image.width(),
                height: image.height(),
                labels: (0..image.width() * image.height())
                    .map(|k| u16::from(k == i))
                    .collect(),
                class_names: vec![],
            };
            Ok(Features {
                width: image.width(),
                height: image.height(),
                keypoints: vec![Keypoint {
                    x: (i % image.width()) as f32,
                    y: (i / image.width()) as f32,
                    score: 1.0,
                    octave: 0,
                    class: None,
                }],
                descriptors: Descriptors::Float {
                    dim: 1,
                    data: vec![1.0],
                },
                labels: Some(labels),
            })
        }
    }

    #[test]
    fn half_scale_is_the_mean_of_each_2x2_block() {
        let data: Vec<f32> = (0..24).map(|v| v as f32 / 24.0).collect();
        let img = GrayImage::new(6, 4, data.clone()).unwrap();
        let r = reduce(&img, 3, 2).unwrap();
        for y in 0..2 {
            for x in 0..3 {
                let m = (data[2 * y * 6 + 2 * x]
                    + data[2 * y * 6 + 2 * x + 1]
                    + data[(2 * y + 1) * 6 + 2 * x]
                    + data[(2 * y + 1) * 6 + 2 * x + 1])
                    / 4.0;
                assert!((r.data()[y * 3 + x] - m).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn any_scale_keeps_a_constant_image_and_the_mean() {
        let img = GrayImage::new(31, 17, vec![0.4; 31 * 17]).unwrap();
        let r = reduce(&img, 23, 12).unwrap();
        assert!(r.data().iter().all(|v| (v - 0.4).abs() < 1e-5));
        // A ramp keeps its mean (area weights sum to one over each output pixel).
        let ramp: Vec<f32> = (0..31 * 17).map(|k| (k % 31) as f32 / 30.0).collect();
        let r = reduce(&GrayImage::new(31, 17, ramp).unwrap(), 31 * 3 / 4, 17).unwrap();
        let mean = r.data().iter().sum::<f32>() / r.data().len() as f32;
        assert!((mean - 0.5).abs() < 1e-3, "{mean}");
    }

    #[test]
    fn keypoints_come_back_in_full_image_coordinates() {
        // A bright 2x2 block at columns 40–41, rows 20–21 of an 80x48 image: its centre is
        // (40.5, 20.5); at half scale it is the pixel (20, 10), which maps back to
        // (20 + ½)·2 − ½ = 40.5.
        let mut data = vec![0.0; 80 * 48];
        for (y, x) in [(20, 40), (20, 41), (21, 40), (21, 41)] {
            data[y * 80 + x] = 1.0;
        }
        let img = GrayImage::new(80, 48, data).unwrap();
        let mut ex = ScaledInput::new(Box::new(Brightest), 0.5).unwrap();
        let f = ex.extract(&img).unwrap();
        assert_eq!((f.width, f.height), (80, 48));
        assert_eq!((f.keypoints[0].x, f.keypoints[0].y), (40.5, 20.5));
        let l = f.labels.unwrap();
        assert_eq!((l.width, l.height), (80, 48));
        assert_eq!(l.labels[20 * 80 + 40], 1);
        assert_eq!(l.labels[20 * 80 + 42], 0);
        // Scale 1 is the inner extractor itself.
        let mut full = ScaledInput::new(Box::new(Brightest), 1.0).unwrap();
        assert_eq!(full.extract(&img).unwrap().keypoints[0].x, 40.0);
    }

    #[test]
    fn enlargement_interpolates_between_pixel_centres_and_maps_keypoints_back() {
        // A ramp v = x enlarged twice: output column x_s samples x = (x_s + ½)/2 − ½.
        let ramp: Vec<f32> = (0..8 * 3).map(|k| (k % 8) as f32).collect();
        let img = GrayImage::new(8, 3, ramp).unwrap();
        let e = enlarge(&img, 16, 6).unwrap();
        for xs in 0..16 {
            let x = ((xs as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, 7.0);
            assert!((e.data()[2 * 16 + xs] - x).abs() < 1e-6, "{xs}");
        }
        // A constant image stays constant.
        let c = enlarge(&GrayImage::new(5, 4, vec![0.3; 20]).unwrap(), 13, 9).unwrap();
        assert!(c.data().iter().all(|v| (v - 0.3).abs() < 1e-6));
        assert!(enlarge(&img, 4, 6).is_err());
        // The brightest pixel (10, 7) of a 40x24 image: at scale 2 the enlarged image's
        // brightest pixel is one of (20..=21, 14..=15), which maps back to 9.75 or 10.25.
        let mut data = vec![0.0; 40 * 24];
        data[7 * 40 + 10] = 1.0;
        let mut ex = ScaledInput::new(Box::new(Brightest), 2.0).unwrap();
        let f = ex.extract(&GrayImage::new(40, 24, data).unwrap()).unwrap();
        assert_eq!((f.width, f.height), (40, 24));
        let k = &f.keypoints[0];
        assert!(
            (k.x - 10.0).abs() <= 0.25 && (k.y - 7.0).abs() <= 0.25,
            "{k:?}"
        );
        assert_eq!(f.labels.unwrap().width, 40);
    }

    #[test]
    fn auto_scale_enlarges_only_images_smaller_than_the_training_size() {
        assert_eq!(auto_input_scale(1241, 376), 1.0);
        assert_eq!(auto_input_scale(620, 188), 1.0);
        assert_eq!(auto_input_scale(320, 240), 1.0);
        assert_eq!(auto_input_scale(416, 128), 3.0);
        // 319x239 is just under the training size: 2x reaches 304 964 pixels, 3x 686 169.
        assert_eq!(auto_input_scale(319, 239), 3.0);
        assert_eq!(auto_input_scale(310, 240), 3.0);
        assert_eq!(auto_input_scale(160, 120), 4.0);
        assert_eq!(auto_input_scale(100, 60), 4.0);
        assert_eq!(auto_input_scale(1, 1), MAX_INPUT_SCALE);
        assert_eq!(auto_input_scale(0, 0), MAX_INPUT_SCALE);
    }

    #[test]
    fn scales_outside_the_range_are_refused() {
        for s in [0.0, -0.5, 4.5, f32::NAN, f32::INFINITY] {
            let e = ScaledInput::new(Box::new(Brightest), s).unwrap_err();
            assert!(e.to_string().contains("input_scale"), "{e}");
        }
    }
}
