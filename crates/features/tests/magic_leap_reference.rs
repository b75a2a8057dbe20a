//! Reproduces Magic Leap's reference output of SuperPoint v1 on `dog_color.jpg`
//! (`../shared/data/weights/superpoint_v1/{points,descs}.txt`, made by another implementation
//! with fp16 weights): threshold 0.015, NMS 4, border 10, bilinear sampling.
//!
//! Checks (issue 4): >= 95 % of the reference points found within 1 px, Pearson correlation of
//! the scores >= 0.99, median cosine of the descriptors at those points >= 0.99.
#![cfg(feature = "nn")]

use std::path::{Path, PathBuf};

use ssp_features::nn::superpoint::{Backend, Precision, SuperPointExtractor, SuperPointOptions};
use ssp_features::postprocess::{PostConfig, Sampling};
use ssp_features::{Descriptors, Extractor, Features, GrayImage};

/// The folder of Magic Leap's weights and reference outputs, if its `superpoint.gguf` is there.
fn shared() -> Option<PathBuf> {
    ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf")?;
    Some(ssp_testdata::data_dir().join("weights/superpoint_v1"))
}

fn read_rows(path: &Path) -> Vec<Vec<f32>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect()
}

/// (fraction within 1 px, score correlation, median cosine, matched count).
fn compare(f: &Features, pts: &[Vec<f32>], descs: &[Vec<f32>]) -> (f64, f64, f64) {
    let Descriptors::Float { dim, data } = &f.descriptors else {
        panic!("float descriptors expected")
    };
    let mut ref_s = Vec::new();
    let mut our_s = Vec::new();
    let mut cos = Vec::new();
    for (p, d) in pts.iter().zip(descs) {
        let best = f
            .keypoints
            .iter()
            .enumerate()
            .map(|(i, k)| (i, (k.x - p[0]).hypot(k.y - p[1])))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, dist)) = best {
            if dist <= 1.0 {
                ref_s.push(f64::from(p[2]));
                our_s.push(f64::from(f.keypoints[i].score));
                let o = &data[i * dim..(i + 1) * dim];
                let dot: f32 = o.iter().zip(d).map(|(a, b)| a * b).sum();
                let nr: f32 = d.iter().map(|v| v * v).sum::<f32>().sqrt();
                cos.push(f64::from(dot / nr));
            }
        }
    }
    let n = ref_s.len() as f64;
    let (mr, mo) = (ref_s.iter().sum::<f64>() / n, our_s.iter().sum::<f64>() / n);
    let cov: f64 = ref_s
        .iter()
        .zip(&our_s)
        .map(|(a, b)| (a - mr) * (b - mo))
        .sum();
    let vr: f64 = ref_s.iter().map(|a| (a - mr).powi(2)).sum();
    let vo: f64 = our_s.iter().map(|b| (b - mo).powi(2)).sum();
    cos.sort_by(f64::total_cmp);
    (
        n / pts.len() as f64,
        cov / (vr * vo).sqrt(),
        cos[cos.len() / 2],
    )
}

fn run(
    sampling: Sampling,
    precision: Precision,
    backend: Backend,
) -> Option<(f64, f64, f64, usize)> {
    let dir = shared()?;
    let mut ex = SuperPointExtractor::from_file(
        &dir.join("superpoint.gguf"),
        None,
        options(sampling, precision, backend),
    )
    .unwrap();
    reference_figures(
        &dir,
        &mut ex,
        &format!("{sampling:?} {precision:?} {backend:?}"),
    )
}

fn options(sampling: Sampling, precision: Precision, backend: Backend) -> SuperPointOptions {
    let post = PostConfig {
        threshold: 0.015,
        nms_radius: 4,
        border: 10,
        sampling,
        ..PostConfig::default()
    };
    SuperPointOptions {
        post,
        precision,
        backend,
        ..SuperPointOptions::default()
    }
}

/// The reference comparison of `ex` on `dog_color.jpg`.
fn reference_figures(
    dir: &Path,
    ex: &mut SuperPointExtractor,
    what: &str,
) -> Option<(f64, f64, f64, usize)> {
    let img = GrayImage::load(&dir.join("dog_color.jpg")).unwrap();
    assert_eq!((img.width(), img.height()), (640, 480));
    let f = ex.extract(&img).unwrap();
    let pts = read_rows(&dir.join("points.txt"));
    let descs = read_rows(&dir.join("descs.txt"));
    assert_eq!(pts.len(), 630);
    assert_eq!(descs.len(), 630);
    assert!(descs.iter().all(|d| d.len() == 256));
    let (frac, corr, cos) = compare(&f, &pts, &descs);
    eprintln!(
        "{what}: {} keypoints (reference 630), {:.1} % within 1 px, score r = {corr:.5}, median cosine = {cos:.5}",
        f.len(),
        100.0 * frac
    );
    Some((frac, corr, cos, f.len()))
}

#[test]
fn sp_v1_reproduces_magic_leap_reference() {
    let Some((frac, corr, cos, n)) = run(Sampling::Bilinear, Precision::F32, Backend::OneDnn)
    else {
        return;
    };
    assert!(
        frac >= 0.95,
        "only {:.1} % of the reference points found",
        100.0 * frac
    );
    assert!(corr >= 0.99, "score correlation {corr}");
    assert!(cos >= 0.99, "median descriptor cosine {cos}");
    assert!((600..=660).contains(&n), "{n} keypoints");
}

#[test]
fn bicubic_descriptors_stay_close_to_bilinear_reference() {
    let Some((frac, _, cos, _)) = run(Sampling::Bicubic, Precision::F32, Backend::OneDnn) else {
        return;
    };
    assert!(frac >= 0.95);
    // Different interpolation, same coarse map: still very similar.
    assert!(cos >= 0.9, "median descriptor cosine {cos}");
}

#[test]
fn eager_tch_path_reproduces_the_reference_too() {
    let Some((frac, corr, cos, _)) = run(Sampling::Bilinear, Precision::F32, Backend::Eager) else {
        return;
    };
    assert!(
        frac >= 0.95 && corr >= 0.99 && cos >= 0.99,
        "{frac} {corr} {cos}"
    );
}

#[test]
fn channels_last_f32_reproduces_the_reference() {
    let Some((frac, corr, cos, _)) = run(Sampling::Bilinear, Precision::F32, Backend::ChannelsLast)
    else {
        return;
    };
    assert!(
        frac >= 0.95 && corr >= 0.99 && cos >= 0.99,
        "{frac} {corr} {cos}"
    );
}

#[test]
fn channels_last_bf16_stays_close_to_the_reference() {
    let Some((frac, corr, cos, _)) =
        run(Sampling::Bilinear, Precision::Bf16, Backend::ChannelsLast)
    else {
        return;
    };
    // bf16 has an 8-bit mantissa: a few points move or swap, descriptors stay very close.
    assert!(frac >= 0.93, "{frac}");
    assert!(corr >= 0.99, "{corr}");
    assert!(cos >= 0.99, "{cos}");
}

#[test]
fn bf16_path_stays_close_to_the_reference() {
    let Some((frac, corr, cos, _)) = run(Sampling::Bilinear, Precision::Bf16, Backend::OneDnn)
    else {
        return;
    };
    // bf16 has an 8-bit mantissa: a few points move or swap, descriptors stay very close.
    assert!(frac >= 0.93, "{frac}");
    assert!(corr >= 0.99, "{corr}");
    assert!(cos >= 0.99, "{cos}");
}

/// `ssp weights from-v1`: sp-v1's weights carried into `ssp` with identity BatchNorms still
/// reproduce the reference (inference uses the running statistics, which the calibration makes
/// an exact identity), and in training mode (batch statistics) the network stays close to it on
/// the calibration images.
#[test]
fn sp_v1_carried_into_ssp_reproduces_reference() {
    use ssp_features::nn::net;
    use ssp_features::nn::transplant::sp_from_v1;
    use ssp_features::weights::{self, Arch};
    let Some(dir) = shared() else { return };
    let v1 = weights::read_weights(&dir.join("superpoint.gguf"), Some(Arch::SpV1)).unwrap();
    // Calibration on other photos than the test image, at the joint training size.
    let photos = dir.join("../../photos/skimage");
    let calib: Vec<GrayImage> = ["astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg"]
        .iter()
        .map(|f| {
            let img = image::open(photos.join(f)).unwrap();
            let img = img.resize_exact(160, 120, image::imageops::FilterType::Triangle);
            GrayImage::from_rgb8(160, 120, img.to_rgb8().as_raw()).unwrap()
        })
        .collect();
    let w = sp_from_v1(&v1, Arch::Ssp, 11, vec![], &calib, 0).unwrap();
    assert_eq!(w.meta.arch, Arch::Ssp);
    assert_eq!(w.meta.num_classes, 11);
    let opts = options(Sampling::Bilinear, Precision::F32, Backend::OneDnn);
    let mut ex = SuperPointExtractor::new(&w, opts).unwrap();
    let (frac, corr, cos, n) = reference_figures(&dir, &mut ex, "sp-v1 → ssp").unwrap();
    assert!(frac >= 0.95, "{:.1} % found", 100.0 * frac);
    assert!(corr >= 0.99, "score correlation {corr}");
    assert!(cos >= 0.99, "median descriptor cosine {cos}");
    assert!((600..=660).contains(&n), "{n} keypoints");

    // Training mode on the calibration batch: batch statistics = the calibrated ones.
    let mut vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let model = net::build(&vs, Arch::Ssp, 11);
    net::load_into(&mut vs, &w).unwrap();
    let data: Vec<f32> = calib.iter().flat_map(|g| g.data().to_vec()).collect();
    let x = tch::Tensor::from_slice(&data).view([4, 1, 120, 160]);
    let (eval, train) = tch::no_grad(|| {
        (
            model.forward(&x, false, false),
            model.forward(&x, true, false),
        )
    });
    let rel = |a: &tch::Tensor, b: &tch::Tensor| {
        let d: f64 = (a - b).abs().max().double_value(&[]);
        let s: f64 = a.abs().max().double_value(&[]);
        d / s
    };
    let r_logits = rel(&eval.logits, &train.logits);
    let r_desc = rel(&eval.descriptors, &train.descriptors);
    eprintln!("train vs eval mode on the calibration batch: logits {r_logits:.2e}, descriptors {r_desc:.2e}");
    assert!(r_logits < 1e-3, "logits differ by {r_logits} (relative)");
    assert!(r_desc < 1e-3, "descriptors differ by {r_desc} (relative)");
}
