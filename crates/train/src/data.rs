//! Training samples and batches.
//!
//! A Synthetic Shapes training sample is `generate → homographic warp (image bilinear,
//! keypoints by H, validity mask) → photometric augmentation → cell labels`; every sample is drawn
//! from its own ChaCha stream `(seed, step·2²⁰ + index)` (see [`crate::rng`]), so a batch is a
//! pure function of `(seed, step)` and a resumed run sees exactly the batches it would have seen.

use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::augment::{cell_labels, cell_valid, photometric, PhotometricParams, CELL};
use crate::error::{Result, TrainError};
use crate::raster::Canvas;
use crate::rng::{sample_stream, stream_rng};
use crate::shapes::{generate, pick_primitive, Primitive};
use crate::warp::{invert, sample_homography, warp_image, warp_keypoints, HomographyParams};

/// Salt of the augmentation streams.
const AUGMENT_SALT: u64 = 0x5eed_a116_0000_0001;

/// Options of the Synthetic Shapes stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShapesParams {
    /// Image height (multiple of 8).
    pub height: usize,
    /// Image width (multiple of 8).
    pub width: usize,
    /// Primitives to draw (all nine by default).
    pub primitives: Vec<Primitive>,
    /// Homographic augmentation (`None`: off).
    pub homography: Option<HomographyParams>,
    /// Photometric augmentation.
    pub photometric: PhotometricParams,
}

impl Default for ShapesParams {
    fn default() -> Self {
        Self {
            height: 120,
            width: 160,
            primitives: Primitive::ALL.to_vec(),
            // rpautrat/SuperPoint magic-point_shapes.yaml: patch 0.8, rotation π/2, scaling and
            // perspective 0.2, translation overflow 0.05, artifacts allowed.
            homography: Some(HomographyParams {
                patch_ratio: 0.8,
                translation_overflow: 0.05,
                ..HomographyParams::default()
            }),
            photometric: PhotometricParams::default(),
        }
    }
}

impl ShapesParams {
    /// Checks sizes and ranges.
    pub fn validate(&self) -> Result<()> {
        check_size(self.width, self.height)?;
        if self.primitives.is_empty() {
            return Err(TrainError::InvalidConfig {
                name: "primitives",
                value: "[]".into(),
                reason: "need at least one primitive".into(),
            });
        }
        if let Some(h) = &self.homography {
            h.validate()?;
        }
        Ok(())
    }
}

/// Checks that an image size is a positive multiple of 8.
pub fn check_size(width: usize, height: usize) -> Result<()> {
    if width == 0 || height == 0 || !width.is_multiple_of(CELL) || !height.is_multiple_of(CELL) {
        return Err(TrainError::InvalidConfig {
            name: "image size",
            value: format!("{width}x{height}"),
            reason: "width and height must be positive multiples of 8".into(),
        });
    }
    Ok(())
}

/// One detector-training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorSample {
    /// The image.
    pub image: Canvas,
    /// Keypoints after augmentation.
    pub keypoints: Vec<(f32, f32)>,
    /// Pixel validity (1 inside the warped source).
    pub valid: Vec<u8>,
    /// Cell labels (`H/8 x W/8`).
    pub labels: Vec<i64>,
    /// Cell validity.
    pub cell_valid: Vec<f32>,
    /// The primitive drawn.
    pub primitive: Primitive,
}

/// Generates sample `index` of step `step`.
pub fn shapes_sample(p: &ShapesParams, seed: u64, step: u64, index: u64) -> Result<DetectorSample> {
    let mut rng = stream_rng(seed, sample_stream(step, index));
    let prim = pick_primitive(&mut rng, &p.primitives);
    let s = generate(&mut rng, prim, p.width, p.height);
    // Augmentation draws from its own stream, so the same shape is drawn with and without it.
    let mut rng = stream_rng(seed ^ AUGMENT_SALT, sample_stream(step, index));
    let (w, h) = (p.width, p.height);
    let (mut image, keypoints, valid) = match &p.homography {
        Some(hp) => {
            let H_in_out = sample_homography(&mut rng, hp, w, h)?;
            let H_out_in = invert(&H_in_out)?;
            let (img, valid) = warp_image(&s.image.data, w, h, &H_in_out);
            let k = warp_keypoints(&s.keypoints, &H_out_in, w, h, 0.0);
            // Drop keypoints that landed on invalid pixels (outside the source).
            let k = k
                .into_iter()
                .filter(|&(x, y)| {
                    valid[(y.round() as usize).min(h - 1) * w + (x.round() as usize).min(w - 1)]
                        == 1
                })
                .collect();
            (Canvas { w, h, data: img }, k, valid)
        }
        None => (s.image, s.keypoints, vec![1u8; w * h]),
    };
    photometric(&mut rng, &mut image, &p.photometric);
    let labels = cell_labels(&mut rng, &keypoints, w, h);
    let cell_valid = cell_valid(&valid, w, h);
    Ok(DetectorSample {
        image,
        keypoints,
        valid,
        labels,
        cell_valid,
        primitive: prim,
    })
}

/// A batch of detector samples as tensors.
#[derive(Debug)]
pub struct DetectorBatch {
    /// Images `B x 1 x H x W`.
    pub images: Tensor,
    /// Cell labels `B x H/8 x W/8` (int64).
    pub labels: Tensor,
    /// Cell validity `B x H/8 x W/8` (float).
    pub valid: Tensor,
    /// Keypoints per image (for evaluation).
    pub keypoints: Vec<Vec<(f32, f32)>>,
}

/// Builds batch `step` of size `batch` (samples generated in parallel).
pub fn shapes_batch(
    p: &ShapesParams,
    seed: u64,
    step: u64,
    batch: usize,
    device: Device,
) -> Result<DetectorBatch> {
    let samples: Vec<DetectorSample> = (0..batch as u64)
        .into_par_iter()
        .map(|i| shapes_sample(p, seed, step, i))
        .collect::<Result<_>>()?;
    Ok(detector_batch(&samples, p.width, p.height, device))
}

/// Stacks samples into tensors.
pub fn detector_batch(
    samples: &[DetectorSample],
    w: usize,
    h: usize,
    device: Device,
) -> DetectorBatch {
    let b = samples.len() as i64;
    let (wc, hc) = ((w / CELL) as i64, (h / CELL) as i64);
    let img: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.image.data.iter().copied())
        .collect();
    let lab: Vec<i64> = samples
        .iter()
        .flat_map(|s| s.labels.iter().copied())
        .collect();
    let val: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.cell_valid.iter().copied())
        .collect();
    DetectorBatch {
        images: Tensor::from_slice(&img)
            .view([b, 1, h as i64, w as i64])
            .to_device(device),
        labels: Tensor::from_slice(&lab)
            .view([b, hc, wc])
            .to_kind(Kind::Int64)
            .to_device(device),
        valid: Tensor::from_slice(&val).view([b, hc, wc]).to_device(device),
        keypoints: samples.iter().map(|s| s.keypoints.clone()).collect(),
    }
}

/// Draws an image with its keypoints (red crosses) and invalid pixels tinted blue, as RGB8.
pub fn draw_labels(
    img: &Canvas,
    kps: &[(f32, f32)],
    valid: Option<&[u8]>,
    scale: usize,
) -> image::RgbImage {
    let scale = scale.max(1);
    let (w, h) = (img.w, img.h);
    let mut out = image::RgbImage::new((w * scale) as u32, (h * scale) as u32);
    for y in 0..h * scale {
        for x in 0..w * scale {
            let (sx, sy) = (x / scale, y / scale);
            let g = (img.data[sy * w + sx].clamp(0.0, 1.0) * 255.0).round() as u8;
            let inv = valid.is_some_and(|v| v[sy * w + sx] == 0);
            let px = if inv { [g / 2, g / 2, 128] } else { [g, g, g] };
            out.put_pixel(x as u32, y as u32, image::Rgb(px));
        }
    }
    let s = scale as f32;
    for &(kx, ky) in kps {
        let (cx, cy) = ((kx + 0.5) * s, (ky + 0.5) * s);
        let arm = (s * 1.5).max(2.0) as i32;
        for d in -arm..=arm {
            for (px, py) in [(cx as i32 + d, cy as i32), (cx as i32, cy as i32 + d)] {
                if px >= 0 && py >= 0 && (px as u32) < out.width() && (py as u32) < out.height() {
                    out.put_pixel(px as u32, py as u32, image::Rgb([255, 0, 0]));
                }
            }
        }
    }
    out
}

/// Writes `per_primitive` samples of each primitive to `out`, raw and augmented, with labels.
pub fn shapes_preview(
    out: &Path,
    p: &ShapesParams,
    seed: u64,
    per_primitive: usize,
    scale: usize,
) -> Result<Vec<std::path::PathBuf>> {
    p.validate()?;
    std::fs::create_dir_all(out).map_err(crate::error::io_err(out))?;
    let mut written = Vec::new();
    for (k, prim) in p.primitives.iter().enumerate() {
        for i in 0..per_primitive {
            let one = ShapesParams {
                primitives: vec![*prim],
                ..p.clone()
            };
            let raw = ShapesParams {
                homography: None,
                photometric: PhotometricParams {
                    enable: false,
                    ..p.photometric
                },
                ..one.clone()
            };
            for (tag, params) in [("raw", &raw), ("aug", &one)] {
                let s = shapes_sample(params, seed, k as u64, i as u64)?;
                let img = draw_labels(&s.image, &s.keypoints, Some(&s.valid), scale);
                let path = out.join(format!("{}_{i:02}_{tag}.png", prim.name()));
                img.save(&path).map_err(|e| TrainError::Image {
                    path: path.clone(),
                    reason: e.to_string(),
                })?;
                written.push(path);
            }
        }
    }
    Ok(written)
}
