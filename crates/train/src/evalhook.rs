//! In-loop HPatches-style evaluation of joint training on a small held-out synthetic set.
//!
//! Set: pair `i` is photo `i mod n` of a folder (grey, resized to the training size `W x H`)
//! and its warp `I₂(p) = I₁(H_in_out p)` by a homography drawn from stream `(seed ⊕ salt, i)`
//! with the joint recipe's sampler ([`crate::warp::sample_homography`]); ground truth
//! `H₂₁ = H_in_out⁻¹` maps image-1 pixels to image-2 pixels. Fixed seed, so every evaluation of
//! a run (and of a resumed run) sees the same pairs.
//!
//! Per pair, with the network in evaluation mode and the deployed post-processing
//! (`ssp_features::postprocess::postprocess`: softmax, NMS radius 4, threshold 0.015, border 4,
//! the 1000 best points, bicubic descriptors), the metrics of `ssp_eval::hpatches::metrics`
//! (the same code as `ssp hpatches`):
//! * repeatability at ε = 3 px over the 1000 best points ([`metrics::repeatability`]);
//! * homography estimation at ε = 3: mutual-nearest-neighbour matches (no ratio/threshold, as
//!   brute-force cross-checked matching), RANSAC for `H₂₁` (4-point DLT samples, inliers within
//!   [`RANSAC_THRESHOLD_PX`], [`RANSAC_ITERATIONS`] iterations, seeded; refit by DLT on the
//!   inliers), correct when the mean corner error is ≤ 3 px ([`metrics::corner_error`]);
//! * NN mAP: mutual nearest neighbours with `d < 1.2`, positives = matches within 3 px of the
//!   ground truth (protocol `gt` of `ssp hpatches`), score `max(d) − d`, average precision
//!   (0 without positive).
//!
//! * cell accuracy: the dense cell nearest-neighbour accuracy of the descriptor maps
//!   ([`crate::losses::cell_nn_accuracy`]), a detector-free view of what the descriptor loss
//!   trains.
//!
//! Every figure is the plain mean over pairs. Difference to `ssp hpatches`: its RANSAC is
//! OpenCV's `findHomography`, ours a plain seeded RANSAC (no OpenCV in `ssp-train`), and the set
//! is synthetic at the training size, so the in-loop numbers track training, they are not the
//! table's numbers.

use std::path::Path;

use rand::seq::index::sample;
use rayon::prelude::*;
use ssp_eval::hpatches::metrics::{self, DescriptorRows, Point};
use ssp_features::postprocess::{postprocess, PostConfig, RawMaps, Sampling, CELL};
use ssp_geometry::homography::{homography_dlt, warp_point};
use ssp_geometry::{Mat3, Vec2};
use tch::{Device, Kind, Tensor};

use crate::augment::cell_valid;
use crate::dataset::{list_images, load_gray};
use crate::error::{Result, TrainError};
use crate::losses::cell_nn_accuracy;
use crate::rng::stream_rng;
use crate::runner::Model;
use crate::warp::{invert, sample_homography, warp_image, HomographyParams};

/// Salt of the held-out set's seed.
const EVAL_SALT: u64 = 0x4e7a_11d0_0000_0002;
/// Keypoints kept per image (the HPatches protocol's 1000 best, pytorch-superpoint).
pub const TOP_K: usize = metrics::REPEATABILITY_TOP_K;
/// Distance of a correct point / the homography threshold ε (px).
pub const EPS_PX: f64 = metrics::CORRECT_DISTANCE_PX;
/// RANSAC inlier threshold (px; OpenCV `findHomography`'s default reprojection threshold is 3).
pub const RANSAC_THRESHOLD_PX: f64 = 3.0;
/// RANSAC iterations (fixed, seeded).
pub const RANSAC_ITERATIONS: usize = 1000;
/// Correspondence radius of the cell accuracy (one cell, the descriptor loss's default).
const CELL_RADIUS_PX: f64 = 8.0;
/// Images per forward pass during evaluation.
const EVAL_CHUNK: usize = 8;
/// Threshold of the cross-checked matching used for the homography (unit descriptors are at
/// most 2 apart, so this keeps every mutual nearest neighbour).
const NO_THRESHOLD: f64 = 4.0;
/// Log column names of the evaluation.
pub const COLUMNS: [&str; 5] = ["eval_rep", "eval_h3", "eval_mAP", "eval_kps", "eval_cell"];

/// One held-out pair.
#[derive(Debug, Clone)]
struct EvalPair {
    img: [Vec<f32>; 2],
    H_2_1: Mat3,
    /// Cells of image 2 wholly inside the warped image 1 (1.0) or not (0.0).
    valid2: Vec<f32>,
}

/// The held-out set.
#[derive(Debug, Clone)]
pub struct HeldOut {
    pairs: Vec<EvalPair>,
    w: usize,
    h: usize,
}

/// Mean metrics over the held-out pairs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalMetrics {
    /// Repeatability at 3 px.
    pub repeatability: f64,
    /// Fraction of pairs whose homography is correct at ε = 3.
    pub homography_3: f64,
    /// NN mAP.
    pub nn_map: f64,
    /// Mean keypoints per image.
    pub keypoints: f64,
    /// Dense cell nearest-neighbour accuracy of the descriptor maps
    /// ([`crate::losses::cell_nn_accuracy`], radius one cell), mean over the pairs where it is
    /// defined (NaN when none).
    pub cell_accuracy: f64,
}

impl EvalMetrics {
    /// Values in [`COLUMNS`] order.
    pub fn columns(&self) -> Vec<f64> {
        vec![
            self.repeatability,
            self.homography_3,
            self.nn_map,
            self.keypoints,
            self.cell_accuracy,
        ]
    }
}

impl HeldOut {
    /// Builds `n_pairs` pairs from the images of `folder` (unreadable files skipped with a
    /// warning; none readable is an error).
    pub fn build(
        folder: &Path,
        w: usize,
        h: usize,
        n_pairs: usize,
        homography: &HomographyParams,
        seed: u64,
    ) -> Result<Self> {
        let mut images = Vec::new();
        let mut skipped = 0usize;
        for f in list_images(folder)? {
            match load_gray(&f, w, h)? {
                Some((img, _, _)) => images.push(img),
                None => skipped += 1,
            }
        }
        if images.is_empty() || n_pairs == 0 {
            return Err(TrainError::EmptyDataset {
                path: folder.to_path_buf(),
                skipped,
            });
        }
        let pairs = (0..n_pairs)
            .map(|i| -> Result<EvalPair> {
                let mut rng = stream_rng(seed ^ EVAL_SALT, i as u64);
                let img1 = images[i % images.len()].clone();
                let H_in_out = sample_homography(&mut rng, homography, w, h)?;
                let (img2, valid2px) = warp_image(&img1, w, h, &H_in_out);
                Ok(EvalPair {
                    img: [img1, img2],
                    H_2_1: invert(&H_in_out)?,
                    valid2: cell_valid(&valid2px, w, h),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { pairs, w, h })
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    /// True without pairs.
    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }

    /// Evaluates `model` (evaluation mode, no gradient).
    pub fn evaluate(&self, model: &Model, seed: u64) -> Result<EvalMetrics> {
        let (w, h) = (self.w, self.h);
        let images: Vec<&[f32]> = self
            .pairs
            .iter()
            .flat_map(|p| [p.img[0].as_slice(), p.img[1].as_slice()])
            .collect();
        let raws = forward_raw(model, &images, w, h)?;
        let post = PostConfig {
            top_k: Some(TOP_K),
            sampling: Sampling::Bicubic,
            ..PostConfig::default()
        };
        let feats = raws
            .par_iter()
            .map(|r| postprocess(r, w, h, &post).map_err(TrainError::from))
            .collect::<Result<Vec<_>>>()?;
        let per_pair: Vec<(f64, f64, f64)> = self
            .pairs
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                let (k1, d1) = &feats[2 * i];
                let (k2, d2) = &feats[2 * i + 1];
                let dim = raws[2 * i].dim;
                let pts = |k: &[ssp_features::Keypoint]| -> Vec<Point> {
                    k.iter()
                        .map(|q| [f64::from(q.x), f64::from(q.y), f64::from(q.score)])
                        .collect()
                };
                let (p1, p2) = (pts(k1), pts(k2));
                let rep = metrics::repeatability(&p1, &p2, &p.H_2_1, (w, h), (w, h), TOP_K, EPS_PX);
                let rows = |d: &Vec<f32>| DescriptorRows::Float {
                    dim,
                    data: d.clone(),
                };
                let (r1, r2) = (rows(d1), rows(d2));
                let mut rng = stream_rng(seed ^ EVAL_SALT, (1 << 32) | i as u64);
                let correct = metrics::mutual_nearest(&r1, &r2, NO_THRESHOLD)
                    .and_then(|m| {
                        let s: Vec<Vec2> = m.iter().map(|&(a, _, _)| xy(&p1[a])).collect();
                        let d: Vec<Vec2> = m.iter().map(|&(_, b, _)| xy(&p2[b])).collect();
                        ransac_homography(&s, &d, &mut rng)
                    })
                    .and_then(|H| metrics::corner_error(&H, &p.H_2_1, w, h))
                    .is_some_and(|e| e <= EPS_PX);
                let ap = metrics::mutual_nearest(&r1, &r2, metrics::NN_THRESHOLD)
                    .and_then(|m| {
                        let dmax = m.iter().map(|x| x.2).fold(0.0, f64::max);
                        let labels: Vec<bool> = m
                            .iter()
                            .map(|&(a, b, _)| {
                                metrics::correct_under(&p.H_2_1, &p1[a], &p2[b], EPS_PX)
                            })
                            .collect();
                        let scores: Vec<f64> = m.iter().map(|x| dmax - x.2).collect();
                        metrics::average_precision(&labels, &scores)
                    })
                    .unwrap_or(0.0);
                (rep.repeatability, if correct { 1.0 } else { 0.0 }, ap)
            })
            .collect();
        let cells: Vec<f64> = self
            .pairs
            .iter()
            .enumerate()
            .map(|(i, p)| cell_accuracy(&raws[2 * i], &raws[2 * i + 1], p))
            .collect::<Result<Vec<Option<f64>>>>()?
            .into_iter()
            .flatten()
            .collect();
        let n = per_pair.len().max(1) as f64;
        let kps =
            feats.iter().map(|(k, _)| k.len() as f64).sum::<f64>() / feats.len().max(1) as f64;
        Ok(EvalMetrics {
            repeatability: per_pair.iter().map(|x| x.0).sum::<f64>() / n,
            homography_3: per_pair.iter().map(|x| x.1).sum::<f64>() / n,
            nn_map: per_pair.iter().map(|x| x.2).sum::<f64>() / n,
            keypoints: kps,
            cell_accuracy: if cells.is_empty() {
                f64::NAN
            } else {
                cells.iter().sum::<f64>() / cells.len() as f64
            },
        })
    }
}

/// [`cell_nn_accuracy`] of one pair's raw descriptor maps (`hc x wc x D` each).
fn cell_accuracy(r1: &RawMaps, r2: &RawMaps, p: &EvalPair) -> Result<Option<f64>> {
    let (hc, wc, dim) = (r1.hc as i64, r1.wc as i64, r1.dim as i64);
    let map = |r: &RawMaps| {
        Tensor::from_slice(&r.descriptors)
            .view([1, hc, wc, dim])
            .permute([0, 3, 1, 2])
    };
    let H = &p.H_2_1;
    let h: Vec<f32> = (0..9).map(|k| H[(k / 3, k % 3)] as f32).collect();
    let valid1 = Tensor::ones([1, hc, wc], (Kind::Float, Device::Cpu));
    let valid2 = Tensor::from_slice(&p.valid2).view([1, hc, wc]);
    cell_nn_accuracy(
        &map(r1),
        &map(r2),
        &Tensor::from_slice(&h).view([1, 3, 3]),
        &valid1,
        &valid2,
        CELL_RADIUS_PX,
    )
}

fn xy(p: &Point) -> Vec2 {
    Vec2::new(p[0], p[1])
}

/// Raw maps (logits `65 x hc x wc`, descriptors `hc x wc x D`) of `images` (`w x h`, multiples
/// of 8), in evaluation mode.
fn forward_raw(model: &Model, images: &[&[f32]], w: usize, h: usize) -> Result<Vec<RawMaps>> {
    let dev = model.vs.device();
    let (hc, wc) = (h / CELL, w / CELL);
    let mut out = Vec::with_capacity(images.len());
    for chunk in images.chunks(EVAL_CHUNK) {
        let flat: Vec<f32> = chunk.iter().flat_map(|i| i.iter().copied()).collect();
        let maps = tch::no_grad(|| -> Result<Vec<RawMaps>> {
            let x = Tensor::from_slice(&flat)
                .view([chunk.len() as i64, 1, h as i64, w as i64])
                .to_device(dev);
            let o = model.net.forward(&x, false, false);
            let dim = o.descriptors.size().get(1).copied().unwrap_or(0) as usize;
            let cpu = |t: &Tensor| -> Result<Vec<f32>> {
                Ok(Vec::<f32>::try_from(
                    t.to_kind(Kind::Float)
                        .to_device(Device::Cpu)
                        .contiguous()
                        .flatten(0, -1),
                )?)
            };
            let logits = cpu(&o.logits)?;
            // B x D x hc x wc → B x hc x wc x D.
            let desc = cpu(&o.descriptors.permute([0, 2, 3, 1]))?;
            let (pl, pd) = (
                ssp_features::postprocess::DETECTOR_CHANNELS * hc * wc,
                dim * hc * wc,
            );
            Ok((0..chunk.len())
                .map(|k| RawMaps {
                    hc,
                    wc,
                    logits: logits[k * pl..(k + 1) * pl].to_vec(),
                    dim,
                    descriptors: desc[k * pd..(k + 1) * pd].to_vec(),
                })
                .collect())
        })?;
        out.extend(maps);
    }
    Ok(out)
}

/// Number of RANSAC inliers of `H` (image-1 → image-2 reprojection within the threshold).
fn inliers(H: &Mat3, src: &[Vec2], dst: &[Vec2]) -> Vec<bool> {
    src.iter()
        .zip(dst)
        .map(|(s, d)| warp_point(H, s).is_some_and(|q| (q - d).norm() <= RANSAC_THRESHOLD_PX))
        .collect()
}

/// Seeded RANSAC homography `dst ≈ H src` (see the module doc); `None` with fewer than 4
/// matches or when no minimal sample gives a model.
pub fn ransac_homography<R: rand::Rng>(src: &[Vec2], dst: &[Vec2], rng: &mut R) -> Option<Mat3> {
    const MIN_SAMPLE: usize = 4;
    let n = src.len().min(dst.len());
    if n < MIN_SAMPLE {
        return None;
    }
    let mut best: Option<(usize, Mat3)> = None;
    for _ in 0..RANSAC_ITERATIONS {
        let idx = sample(rng, n, MIN_SAMPLE);
        let s: Vec<Vec2> = idx.iter().map(|i| src[i]).collect();
        let d: Vec<Vec2> = idx.iter().map(|i| dst[i]).collect();
        let Ok(H) = homography_dlt(&s, &d) else {
            continue;
        };
        let c = inliers(&H, src, dst).iter().filter(|&&b| b).count();
        if best.as_ref().is_none_or(|(bc, _)| c > *bc) {
            best = Some((c, H));
        }
    }
    let (_, H) = best?;
    let mask = inliers(&H, src, dst);
    let s: Vec<Vec2> = src
        .iter()
        .zip(&mask)
        .filter(|x| *x.1)
        .map(|x| *x.0)
        .collect();
    let d: Vec<Vec2> = dst
        .iter()
        .zip(&mask)
        .filter(|x| *x.1)
        .map(|x| *x.0)
        .collect();
    if s.len() >= MIN_SAMPLE {
        homography_dlt(&s, &d).ok().or(Some(H))
    } else {
        Some(H)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ransac_recovers_a_homography_despite_outliers() {
        let H = Mat3::new(1.1, 0.05, 12.0, -0.03, 0.95, -7.0, 1e-4, -2e-4, 1.0);
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for i in 0..60 {
            let p = Vec2::new((i * 37 % 311) as f64, (i * 53 % 233) as f64);
            src.push(p);
            let q = warp_point(&H, &p).unwrap_or(p);
            // Every fourth match is an outlier 40 px away.
            dst.push(if i % 4 == 0 {
                q + Vec2::new(40.0, -25.0)
            } else {
                q
            });
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let est = ransac_homography(&src, &dst, &mut rng).unwrap();
        let e = metrics::corner_error(&est, &H, 320, 240).unwrap();
        assert!(e < 1e-6, "corner error {e}");
        // Too few matches: no model.
        assert!(ransac_homography(&src[..3], &dst[..3], &mut rng).is_none());
    }
}
