//! Running an extractor on a reduced copy of the image ([`ScaledInput`]).
//!
//! The network's cost grows with the pixel count, so detecting on the image shrunk by a factor
//! `s ∈ (0, 1]` costs about `s²` of the full-size pass (`ssp run --input-scale`). The reduced
//! image is an area average: output pixel `(x, y)` is the mean of the input over the square
//! `[x/s, (x+1)/s) × [y/s, (y+1)/s)`, each input pixel weighted by the fraction of it that the
//! square covers (separable; exact 2x2 means for `s = ½`). The reduced size is
//! `(⌊W·s⌋, ⌊H·s⌋)` with the factors `s_x = W_s / W`, `s_y = H_s / H` actually obtained.
//!
//! Keypoints come back in the coordinates of the full image. With pixel centres at integers,
//! a position `x_s` in the reduced image covers `[x_s − ½, x_s + ½] / s_x` of the input, so
//! `x = (x_s + ½) / s_x − ½` (and the same for `y`). Descriptors and scores are unchanged; a
//! semantic label map is brought back to the full size by nearest neighbour.
//!
//! The positions are then only as precise as the reduced image's pixels (`1/s` input pixels):
//! the keypoints keep octave 0, so SLAM weighs them as full-resolution detections
//! (docs/RESULTS.md measures what that costs on the `kitti00` render).

use super::{Extractor, Features, GrayImage, LabelMap};
use crate::error::{FeatureError, Result};

/// An extractor run on the image reduced by `scale` (see the module doc).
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
    /// Wraps `inner`; `scale` must be in `(0, 1]`.
    pub fn new(inner: Box<dyn Extractor>, scale: f32) -> Result<Self> {
        check_scale(scale)?;
        Ok(Self { inner, scale })
    }

    /// The reduction factor.
    pub fn scale(&self) -> f32 {
        self.scale
    }
}

/// Checks that `scale` is in `(0, 1]`.
pub fn check_scale(scale: f32) -> Result<()> {
    if scale.is_finite() && scale > 0.0 && scale <= 1.0 {
        Ok(())
    } else {
        Err(FeatureError::InvalidConfig {
            name: "input_scale",
            value: scale.to_string(),
            reason: "must be in (0, 1] (1 = the full image)".into(),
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
        if self.scale >= 1.0 {
            return self.inner.extract(image);
        }
        let (w, h) = (image.width(), image.height());
        let ws = ((w as f64 * f64::from(self.scale)).floor() as usize).max(1);
        let hs = ((h as f64 * f64::from(self.scale)).floor() as usize).max(1);
        let small = reduce(image, ws, hs)?;
        let mut f = self.inner.extract(&small)?;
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
    fn scales_outside_zero_to_one_are_refused() {
        for s in [0.0, -0.5, 1.5, f32::NAN] {
            let e = ScaledInput::new(Box::new(Brightest), s).unwrap_err();
            assert!(e.to_string().contains("input_scale"), "{e}");
        }
    }
}
