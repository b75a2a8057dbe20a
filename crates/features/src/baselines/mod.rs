//! ORB and SIFT baselines through OpenCV (feature `opencv`), behind the same [`Extractor`] trait.
//!
//! * ORB (Rublee et al. 2011) with ORB-SLAM2's KITTI settings (`KITTI00-02.yaml`:
//!   `nFeatures: 2000`, `scaleFactor: 1.2`, `nLevels: 8`, `iniThFAST: 20`); OpenCV's ORB replaces
//!   ORB-SLAM2's own extractor (which spreads FAST corners with a quadtree), so the spatial
//!   distribution differs. Descriptors: 32-byte bit strings (Hamming).
//! * SIFT (Lowe 2004) with OpenCV's defaults (`nOctaveLayers 3`, `contrastThreshold 0.04`,
//!   `edgeThreshold 10`, `sigma 1.6`, no feature cap). Descriptors: 128 floats (L2), as OpenCV
//!   returns them (not re-normalised).
//!
//! The grey image is converted to 8 bits by `round(255 v)`. Keypoints are sorted by decreasing
//! detector response; `octave` is the pyramid level (SIFT's packed octave is decoded, levels
//! below 0, i.e. the upsampled octave, are reported as 0).

use opencv::core::{KeyPoint, Mat, Ptr, Vector};
use opencv::features2d::{ORB_ScoreType, ORB, SIFT};
use opencv::prelude::*;

use crate::error::{FeatureError, Result};
use crate::types::{DescriptorKind, Descriptors, Extractor, Features, GrayImage, Keypoint};

/// ORB-SLAM2 KITTI settings: number of features.
pub const ORB_FEATURES: i32 = 2000;
/// ORB-SLAM2 KITTI settings: pyramid scale factor.
pub const ORB_SCALE: f32 = 1.2;
/// ORB-SLAM2 KITTI settings: pyramid levels.
pub const ORB_LEVELS: i32 = 8;
/// ORB-SLAM2 KITTI settings: FAST threshold (`iniThFAST`).
pub const ORB_FAST_THRESHOLD: i32 = 20;
/// ORB patch size and edge threshold (OpenCV's and ORB-SLAM2's 31).
pub const ORB_PATCH: i32 = 31;
/// ORB descriptor length in bytes.
pub const ORB_BYTES: usize = 32;
/// SIFT descriptor length.
pub const SIFT_DIM: usize = 128;

fn to_mat(image: &GrayImage) -> Result<Mat> {
    let u8s = image.to_u8();
    let m = Mat::new_rows_cols_with_data(image.height() as i32, image.width() as i32, &u8s)?;
    Ok(m.try_clone()?)
}

fn convert(kps: &Vector<KeyPoint>, desc: &Mat, image: &GrayImage, sift: bool) -> Result<Features> {
    let n = kps.len();
    let mut order: Vec<usize> = (0..n).collect();
    let resp: Vec<f32> = kps.iter().map(|k| k.response()).collect();
    order.sort_by(|&a, &b| resp[b].total_cmp(&resp[a]));
    let keypoints: Vec<Keypoint> = order
        .iter()
        .map(|&i| -> Result<Keypoint> {
            let k = kps.get(i)?;
            let octave = if sift {
                // OpenCV packs octave | layer << 8 | ...; the octave is a signed byte.
                (k.octave() & 0xFF) as u8 as i8
            } else {
                k.octave() as i8
            };
            Ok(Keypoint {
                x: k.pt().x,
                y: k.pt().y,
                score: k.response(),
                octave: octave.max(0) as u8,
                class: None,
            })
        })
        .collect::<Result<_>>()?;
    let rows = desc.rows() as usize;
    if rows != n {
        return Err(FeatureError::DescriptorMismatch(format!(
            "OpenCV returned {n} keypoints but {rows} descriptors"
        )));
    }
    let descriptors = if sift {
        let mut data = Vec::with_capacity(n * SIFT_DIM);
        for &i in &order {
            let row: &[f32] = desc.at_row(i as i32)?;
            data.extend_from_slice(&row[..SIFT_DIM]);
        }
        Descriptors::Float {
            dim: SIFT_DIM,
            data,
        }
    } else {
        let mut data = Vec::with_capacity(n * ORB_BYTES);
        for &i in &order {
            let row: &[u8] = desc.at_row(i as i32)?;
            data.extend_from_slice(&row[..ORB_BYTES]);
        }
        Descriptors::Binary {
            bytes: ORB_BYTES,
            data,
        }
    };
    Ok(Features {
        width: image.width(),
        height: image.height(),
        keypoints,
        descriptors,
        labels: None,
    })
}

/// OpenCV ORB with ORB-SLAM2's KITTI parameters.
pub struct OrbExtractor {
    orb: Ptr<ORB>,
}

impl OrbExtractor {
    /// ORB with `n_features`, `scale`, `levels` (ORB-SLAM2 KITTI: 2000, 1.2, 8).
    pub fn new(n_features: i32, scale: f32, levels: i32) -> Result<Self> {
        let orb = ORB::create(
            n_features,
            scale,
            levels,
            ORB_PATCH,
            0,
            2,
            ORB_ScoreType::HARRIS_SCORE,
            ORB_PATCH,
            ORB_FAST_THRESHOLD,
        )?;
        Ok(Self { orb })
    }

    /// ORB-SLAM2's KITTI settings.
    pub fn orb_slam2_kitti() -> Result<Self> {
        Self::new(ORB_FEATURES, ORB_SCALE, ORB_LEVELS)
    }
}

impl Extractor for OrbExtractor {
    fn name(&self) -> &str {
        "orb"
    }

    fn descriptor_kind(&self) -> DescriptorKind {
        DescriptorKind::Binary
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features> {
        let mat = to_mat(image)?;
        let mut kps = Vector::<KeyPoint>::new();
        let mut desc = Mat::default();
        self.orb
            .detect_and_compute(&mat, &opencv::core::no_array(), &mut kps, &mut desc, false)?;
        if kps.is_empty() {
            return Ok(Features {
                width: image.width(),
                height: image.height(),
                keypoints: Vec::new(),
                descriptors: Descriptors::Binary {
                    bytes: ORB_BYTES,
                    data: Vec::new(),
                },
                labels: None,
            });
        }
        convert(&kps, &desc, image, false)
    }
}

/// OpenCV SIFT with default parameters.
pub struct SiftExtractor {
    sift: Ptr<SIFT>,
}

impl SiftExtractor {
    /// SIFT with OpenCV's defaults.
    pub fn new() -> Result<Self> {
        Ok(Self {
            sift: SIFT::create_def()?,
        })
    }
}

impl Extractor for SiftExtractor {
    fn name(&self) -> &str {
        "sift"
    }

    fn descriptor_kind(&self) -> DescriptorKind {
        DescriptorKind::Float
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features> {
        let mat = to_mat(image)?;
        let mut kps = Vector::<KeyPoint>::new();
        let mut desc = Mat::default();
        self.sift.detect_and_compute(
            &mat,
            &opencv::core::no_array(),
            &mut kps,
            &mut desc,
            false,
        )?;
        if kps.is_empty() {
            return Ok(Features {
                width: image.width(),
                height: image.height(),
                keypoints: Vec::new(),
                descriptors: Descriptors::Float {
                    dim: SIFT_DIM,
                    data: Vec::new(),
                },
                labels: None,
            });
        }
        convert(&kps, &desc, image, true)
    }
}

#[cfg(test)]
mod tests;
