//! The evaluation driver: for every sequence, load and preprocess its six images, extract
//! features with the caller's extractor (sequentially: a network already uses every core),
//! then compute the five pairs' metrics in parallel with rayon. See the parent module for the
//! protocol and [`super::metrics`] for the formulas.

use std::path::Path;
use std::time::Instant;

use rayon::prelude::*;
use ssp_datasets::hpatches::{Sequence, IMAGES_PER_SEQUENCE};
use ssp_geometry::{Mat3, Vec2};

use super::cv::{self, Prepared};
use super::metrics::{
    self, DescriptorRows, Point, CORNER_THRESHOLDS, CORRECT_DISTANCE_PX, NN_THRESHOLD,
};
use super::{EvalConfig, PairFlags, PairResult, Protocol, Report, Summary, Timing};
use crate::{EvalError, Result};

/// Features of one preprocessed image, as plain data.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageFeatures {
    /// Width of the image they were extracted from.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// `(x, y, score)` per keypoint.
    pub keypoints: Vec<Point>,
    /// One row per keypoint.
    pub descriptors: DescriptorRows,
}

fn xy(p: &Point) -> Vec2 {
    Vec2::new(p[0], p[1])
}

/// All metrics of one pair: `f1` of image 1, `f2` of image k, `h` = `H'` (image 1 → image k in
/// preprocessed pixels). `path` names the pair in errors.
pub fn evaluate_pair(
    f1: &ImageFeatures,
    f2: &ImageFeatures,
    h: &Mat3,
    cfg: &EvalConfig,
    path: &Path,
) -> Result<PairResult> {
    let t0 = Instant::now();
    let size1 = (f1.width, f1.height);
    let size2 = (f2.width, f2.height);
    let mut flags = PairFlags {
        no_keypoints1: f1.keypoints.is_empty(),
        no_keypoints2: f2.keypoints.is_empty(),
        ..PairFlags::default()
    };
    // Repeatability and localisation error.
    let rep = metrics::repeatability(
        &f1.keypoints,
        &f2.keypoints,
        h,
        size1,
        size2,
        cfg.repeatability_top_k,
        CORRECT_DISTANCE_PX,
    );
    flags.nothing_repeated = rep.mle.is_none();

    // Homography estimation from cross-checked brute-force matches.
    let matches = cv::bf_cross_check(&f1.descriptors, &f2.descriptors, path)?;
    let src: Vec<Vec2> = matches.iter().map(|&(i, _)| xy(&f1.keypoints[i])).collect();
    let dst: Vec<Vec2> = matches.iter().map(|&(_, j)| xy(&f2.keypoints[j])).collect();
    let estimate = cv::ransac_homography(&src, &dst, path)?;
    let corner_error = estimate
        .as_ref()
        .and_then(|(he, _)| metrics::corner_error(he, h, f1.width, f1.height));
    flags.no_homography = corner_error.is_none();
    let mut correct = [false; CORNER_THRESHOLDS.len()];
    if let Some(e) = corner_error {
        for (c, eps) in correct.iter_mut().zip(CORNER_THRESHOLDS) {
            *c = e <= eps;
        }
    }
    let correct_matches = match cfg.protocol {
        Protocol::Paper => estimate
            .as_ref()
            .map_or(0, |(_, inl)| inl.iter().filter(|&&b| b).count()),
        Protocol::Gt => matches
            .iter()
            .filter(|&&(i, j)| {
                metrics::correct_under(h, &f1.keypoints[i], &f2.keypoints[j], CORRECT_DISTANCE_PX)
            })
            .count(),
    };
    let visible2 = metrics::visible_in_image1(&f2.keypoints, h, size1, cfg.repo_ms_denominator);
    let matching_score = metrics::matching_score(correct_matches, f1.keypoints.len(), visible2);

    // NN mAP on mutual nearest neighbours.
    let nn = metrics::mutual_nearest(&f1.descriptors, &f2.descriptors, NN_THRESHOLD).ok_or_else(
        || EvalError::Hpatches {
            path: path.to_path_buf(),
            message: "descriptors of the two images cannot be compared".into(),
        },
    )?;
    let positives: Vec<bool> = match cfg.protocol {
        Protocol::Paper => {
            let s: Vec<Vec2> = nn.iter().map(|&(i, _, _)| xy(&f1.keypoints[i])).collect();
            let d: Vec<Vec2> = nn.iter().map(|&(_, j, _)| xy(&f2.keypoints[j])).collect();
            cv::ransac_homography(&s, &d, path)?
                .map_or_else(|| vec![false; nn.len()], |(_, inl)| inl)
        }
        Protocol::Gt => nn
            .iter()
            .map(|&(i, j, _)| {
                metrics::correct_under(h, &f1.keypoints[i], &f2.keypoints[j], CORRECT_DISTANCE_PX)
            })
            .collect(),
    };
    let dmax = nn.iter().map(|m| m.2).fold(f64::NEG_INFINITY, f64::max);
    let scores: Vec<f64> = nn.iter().map(|m| dmax - m.2).collect();
    let nn_map = metrics::average_precision(&positives, &scores).unwrap_or(0.0);

    Ok(PairResult {
        sequence: String::new(),
        kind: ssp_datasets::hpatches::SequenceKind::Other,
        k: 0,
        n1: f1.keypoints.len(),
        n2: f2.keypoints.len(),
        matches: matches.len(),
        correct_matches,
        corner_error,
        correct,
        repeatability: rep.repeatability,
        mle: rep.mle,
        nn_map,
        matching_score,
        flags,
        metric_ms: t0.elapsed().as_secs_f64() * 1e3,
    })
}

fn check_features(f: &ImageFeatures, prep: &Prepared, path: &Path) -> Result<()> {
    let bad = |message: String| EvalError::Hpatches {
        path: path.to_path_buf(),
        message,
    };
    if f.keypoints.len() != f.descriptors.len() {
        return Err(bad(format!(
            "extractor returned {} keypoints but {} descriptors",
            f.keypoints.len(),
            f.descriptors.len()
        )));
    }
    if (f.width, f.height) != (prep.width, prep.height) {
        return Err(bad(format!(
            "extractor reports a {}x{} image for a {}x{} input",
            f.width, f.height, prep.width, prep.height
        )));
    }
    if let Some(p) = f
        .keypoints
        .iter()
        .find(|p| !p.iter().all(|v| v.is_finite()))
    {
        return Err(bad(format!("non-finite keypoint {p:?}")));
    }
    Ok(())
}

/// Evaluates `sequences` with `extract` (called once per image, in order, on the preprocessed
/// grey image; its error message is reported with the image's path).
pub fn evaluate<F>(sequences: &[Sequence], cfg: &EvalConfig, mut extract: F) -> Result<Report>
where
    F: FnMut(&Prepared) -> std::result::Result<ImageFeatures, String>,
{
    let t_start = Instant::now();
    let mut pairs = Vec::new();
    let (mut extract_s, mut images) = (0.0f64, 0usize);
    for seq in sequences {
        let prepared: Vec<Prepared> = seq
            .images
            .par_iter()
            .map(|p| {
                let rgb = ssp_datasets::image_io::load_rgb(p)?;
                cv::prepare(&rgb, cfg.resize, cfg.repo_grey, p)
            })
            .collect::<Result<_>>()?;
        let mut feats = Vec::with_capacity(IMAGES_PER_SEQUENCE);
        for (prep, path) in prepared.iter().zip(&seq.images) {
            let t = Instant::now();
            let f = extract(prep).map_err(|message| EvalError::Hpatches {
                path: path.clone(),
                message: format!("extractor failed: {message}"),
            })?;
            extract_s += t.elapsed().as_secs_f64();
            images += 1;
            check_features(&f, prep, path)?;
            feats.push(f);
        }
        let results: Vec<PairResult> = (2..=IMAGES_PER_SEQUENCE)
            .into_par_iter()
            .map(|k| {
                let h = seq.homography(k).ok_or_else(|| EvalError::Hpatches {
                    path: seq.dir.clone(),
                    message: format!("no homography H_1_{k}"),
                })?;
                let hs = cv::scale_homography(h, prepared[0].scale, prepared[k - 1].scale);
                let path = seq.dir.join(format!("{k}.ppm"));
                let mut r = evaluate_pair(&feats[0], &feats[k - 1], &hs, cfg, &path)?;
                r.sequence = seq.name.clone();
                r.kind = seq.kind;
                r.k = k;
                Ok(r)
            })
            .collect::<Result<_>>()?;
        pairs.extend(results);
    }
    let n = pairs.len().max(1) as f64;
    let timing = Timing {
        extract_ms_per_image: extract_s * 1e3 / images.max(1) as f64,
        metric_ms_per_pair: pairs.iter().map(|p| p.metric_ms).sum::<f64>() / n,
        wall_ms_per_pair: t_start.elapsed().as_secs_f64() * 1e3 / n,
    };
    Ok(Report {
        config: *cfg,
        summary: Summary::from_pairs(&pairs),
        pairs,
        timing,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_features(n: usize, seed: u64) -> ImageFeatures {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let keypoints = (0..n)
            .map(|i| {
                [
                    8.0 + 300.0 * rng.random::<f64>(),
                    8.0 + 220.0 * rng.random::<f64>(),
                    1.0 - i as f64 * 1e-4,
                ]
            })
            .collect();
        let mut data = Vec::with_capacity(n * 16);
        for _ in 0..n {
            let row: Vec<f32> = (0..16).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            data.extend(row.iter().map(|v| v / norm));
        }
        ImageFeatures {
            width: 320,
            height: 240,
            keypoints,
            descriptors: DescriptorRows::Float { dim: 16, data },
        }
    }

    #[test]
    fn identical_features_are_perfect() {
        let f = random_features(200, 1);
        for protocol in [Protocol::Paper, Protocol::Gt] {
            let cfg = EvalConfig {
                protocol,
                ..EvalConfig::default()
            };
            let r = evaluate_pair(&f, &f, &Mat3::identity(), &cfg, Path::new("p")).unwrap();
            assert_eq!(r.repeatability, 1.0);
            assert_eq!(r.mle, Some(0.0));
            assert_eq!(r.matches, 200);
            assert_eq!(r.correct_matches, 200);
            assert!(r.correct.iter().all(|&c| c));
            assert!(r.corner_error.unwrap() < 1e-3);
            assert!((r.matching_score - 1.0).abs() < 1e-12);
            assert!((r.nn_map - 1.0).abs() < 1e-12);
            assert!(!r.flags.any());
        }
    }

    #[test]
    fn translated_features() {
        // Image 2 = image 1 shifted by (5, 0): same descriptors, keypoints moved.
        let f1 = random_features(150, 2);
        let mut f2 = f1.clone();
        for p in &mut f2.keypoints {
            p[0] += 5.0;
        }
        let h = Mat3::new(1.0, 0.0, 5.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let r = evaluate_pair(&f1, &f2, &h, &EvalConfig::default(), Path::new("p")).unwrap();
        // Points of image 1 beyond x = 315 leave image 2 and the matching ones of image 2 have
        // their preimage inside; everything inside is repeated exactly.
        assert_eq!(r.repeatability, 1.0);
        assert_eq!(r.mle, Some(0.0));
        assert!(r.correct[0], "corner error {:?}", r.corner_error);
        let visible = f2.keypoints.iter().filter(|p| p[0] - 5.0 <= 319.0).count();
        let expect = 2.0 * 150.0 / (150 + visible) as f64;
        assert!((r.matching_score - expect).abs() < 1e-12);
        // The identity as ground truth: corners off by 5 px, and only the chance neighbours of
        // random points lie within 3 px (the true partner is 5 px away).
        let r = evaluate_pair(
            &f1,
            &f2,
            &Mat3::identity(),
            &EvalConfig::default(),
            Path::new("p"),
        )
        .unwrap();
        assert!(r.repeatability < 0.1, "{}", r.repeatability);
        assert!(
            !r.correct[1] && r.correct[3],
            "corner error {:?}",
            r.corner_error
        );
        assert!((r.corner_error.unwrap() - 5.0).abs() < 1e-3);
    }

    #[test]
    fn swapped_pair_is_consistent() {
        let f1 = random_features(120, 3);
        let mut f2 = f1.clone();
        let h = Mat3::new(1.0, 0.0, 4.0, 0.0, 1.0, -3.0, 0.0, 0.0, 1.0);
        for p in &mut f2.keypoints {
            p[0] += 4.0;
            p[1] -= 3.0;
        }
        let cfg = EvalConfig::default();
        let a = evaluate_pair(&f1, &f2, &h, &cfg, Path::new("p")).unwrap();
        let b = evaluate_pair(&f2, &f1, &h.try_inverse().unwrap(), &cfg, Path::new("p")).unwrap();
        assert!((a.repeatability - b.repeatability).abs() < 1e-12);
        assert!((a.mle.unwrap() - b.mle.unwrap()).abs() < 1e-9);
        assert_eq!(a.matches, b.matches);
        assert_eq!(a.correct, b.correct);
        assert!((a.nn_map - b.nn_map).abs() < 1e-12);
    }

    #[test]
    fn no_keypoints_is_defined_and_flagged() {
        let f = random_features(50, 4);
        let empty = ImageFeatures {
            keypoints: vec![],
            descriptors: DescriptorRows::Float {
                dim: 16,
                data: vec![],
            },
            ..f.clone()
        };
        let r = evaluate_pair(
            &f,
            &empty,
            &Mat3::identity(),
            &EvalConfig::default(),
            Path::new("p"),
        )
        .unwrap();
        assert!(r.flags.no_keypoints2 && r.flags.no_homography && r.flags.nothing_repeated);
        assert_eq!(
            (r.repeatability, r.nn_map, r.matching_score),
            (0.0, 0.0, 0.0)
        );
        assert!(r.correct.iter().all(|&c| !c));
        let r = evaluate_pair(
            &empty,
            &empty,
            &Mat3::identity(),
            &EvalConfig::default(),
            Path::new("p"),
        )
        .unwrap();
        assert!(r.flags.no_keypoints1 && r.flags.no_keypoints2);
        assert_eq!(r.matching_score, 0.0);
        // A mismatch of descriptor kinds is an error naming the pair.
        let binary = ImageFeatures {
            descriptors: DescriptorRows::Binary {
                bytes: 2,
                data: vec![0; 100],
            },
            ..f.clone()
        };
        let e = evaluate_pair(
            &f,
            &binary,
            &Mat3::identity(),
            &EvalConfig::default(),
            Path::new("seq/3.ppm"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("seq/3.ppm"), "{e}");
    }
}
