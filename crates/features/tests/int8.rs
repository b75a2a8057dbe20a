//! The int8 executor against f32 on Magic Leap's sp-v1 weights (GGUF import) and
//! `dog_color.jpg`, with the shipped calibration `models/int8/sp-v1.scales.json`; scales-file
//! errors; calibration determinism.
#![cfg(feature = "nn")]

use std::path::{Path, PathBuf};

use ssp_features::nn::int8::{self, Int8Scales};
use ssp_features::nn::superpoint::{Precision, SuperPointExtractor, SuperPointOptions};
use ssp_features::{Arch, Extractor, FeatureError, GrayImage, WeightSet};

/// The folder of Magic Leap's weights and reference outputs, if its `superpoint.gguf` is there.
fn shared() -> Option<PathBuf> {
    ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf")?;
    Some(ssp_testdata::data_dir().join("weights/superpoint_v1"))
}

fn scales_path() -> PathBuf {
    ssp_testdata::repo_root().join("models/int8/sp-v1.scales.json")
}

fn weights(dir: &Path) -> WeightSet {
    ssp_features::weights::read_weights(&dir.join("superpoint.gguf"), Some(Arch::SpV1)).unwrap()
}

fn extractor(
    w: &WeightSet,
    precision: Precision,
    scales: Option<&Int8Scales>,
) -> SuperPointExtractor {
    let opts = SuperPointOptions {
        precision,
        threads: Some(2),
        ..SuperPointOptions::default()
    };
    let path = scales_path();
    SuperPointExtractor::with_int8_scales(w, opts, scales.map(|s| (s, path.as_path()))).unwrap()
}

#[test]
fn int8_agrees_with_f32_on_the_reference_photo() {
    let Some(dir) = shared() else { return };
    let w = weights(&dir);
    let scales = Int8Scales::load(&scales_path(), Arch::SpV1).unwrap();
    let img = GrayImage::load(&dir.join("dog_color.jpg")).unwrap();
    let f32_features = extractor(&w, Precision::F32, None).extract(&img).unwrap();
    let mut q = extractor(&w, Precision::Int8, Some(&scales));
    let int8_features = q.extract(&img).unwrap();
    let (frac, cos) = f32_features
        .agreement(&int8_features)
        .expect("float descriptors");
    eprintln!(
        "int8 vs f32: {} vs {} keypoints, {:.1} % within 1 px, median cosine {cos:.5}",
        int8_features.len(),
        f32_features.len(),
        100.0 * frac
    );
    // Measured: 96.0 % (648 vs 627 keypoints) and 0.9983 (2 threads, AMX machine).
    assert!(frac >= 0.93, "{frac}");
    assert!(cos >= 0.996, "{cos}");
    let n = (f32_features.len() as f64, int8_features.len() as f64);
    assert!((n.0 - n.1).abs() <= 0.1 * n.0, "{n:?}");
    // A second run (prepacked weights cached for this size) gives the same output.
    let again = q.extract(&img).unwrap();
    assert_eq!(again.keypoints, int8_features.keypoints);
}

#[test]
fn int8_without_scales_is_refused() {
    let Some(dir) = shared() else { return };
    let w = weights(&dir);
    let opts = SuperPointOptions {
        precision: Precision::Int8,
        ..SuperPointOptions::default()
    };
    let e = SuperPointExtractor::new(&w, opts).unwrap_err().to_string();
    assert!(e.contains("int8") && e.contains("scales"), "{e}");
}

/// A valid sp-v1 scales file as JSON.
fn good_json() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(scales_path()).unwrap()).unwrap()
}

fn load_err(v: &serde_json::Value, arch: Arch) -> String {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.scales.json");
    std::fs::write(&p, serde_json::to_string(v).unwrap()).unwrap();
    let e = Int8Scales::load(&p, arch).unwrap_err();
    assert!(matches!(e, FeatureError::Int8Scales { .. }), "{e}");
    let e = e.to_string();
    assert!(e.contains("bad.scales.json"), "{e}");
    e
}

#[test]
fn bad_scales_files_are_clear_errors() {
    assert!(Int8Scales::load(&scales_path(), Arch::SpV1).is_ok());
    // Another architecture.
    let e = load_err(&good_json(), Arch::Sp);
    assert!(e.contains("sp-v1") && e.contains("not sp"), "{e}");
    let mut v = good_json();
    v["arch"] = "ssp".into();
    let e = load_err(&v, Arch::SpV1);
    assert!(e.contains("ssp"), "{e}");
    // Wrong layer count.
    let mut v = good_json();
    v["layers"].as_array_mut().unwrap().pop();
    let e = load_err(&v, Arch::SpV1);
    assert!(e.contains("9 layers") && e.contains("10"), "{e}");
    // Non-positive scales.
    for bad in [0.0, -0.5] {
        let mut v = good_json();
        v["layers"][3]["out_scale"] = bad.into();
        let e = load_err(&v, Arch::SpV1);
        assert!(e.contains("conv2b") && e.contains(&format!("{bad}")), "{e}");
    }
    let mut v = good_json();
    v["input_scale"] = (-1.0).into();
    let e = load_err(&v, Arch::SpV1);
    assert!(e.contains("input_scale = -1"), "{e}");
    // A misnamed layer, a wrong format, and not JSON at all.
    let mut v = good_json();
    v["layers"][0]["name"] = "conv9z".into();
    assert!(load_err(&v, Arch::SpV1).contains("conv9z"));
    let mut v = good_json();
    v["format"] = "other".into();
    assert!(load_err(&v, Arch::SpV1).contains("format other"));
    let e = load_err(&serde_json::json!([1, 2]), Arch::SpV1);
    assert!(e.contains("not a scales file"), "{e}");
    // Non-finite (JSON cannot spell it; in memory).
    let mut s = Int8Scales::load(&scales_path(), Arch::SpV1).unwrap();
    s.layers[8].out_scale = f64::INFINITY;
    let e = s
        .check(Path::new("mem.json"), Arch::SpV1)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("mem.json") && e.contains("convPa") && e.contains("inf"),
        "{e}"
    );
    s.layers[8].out_scale = f64::NAN;
    let e = s
        .check(Path::new("mem.json"), Arch::SpV1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("NaN"), "{e}");
}

#[test]
fn calibration_is_deterministic() {
    let Some(dir) = shared() else { return };
    tch::set_num_threads(2);
    let w = weights(&dir);
    let dog = GrayImage::load(&dir.join("dog_color.jpg")).unwrap();
    // Two small inputs: every fourth pixel of the photo, and a smooth pattern.
    let (sw, sh) = (160, 120);
    let small: Vec<f32> = (0..sw * sh)
        .map(|i| dog.data()[(i / sw) * 4 * dog.width() + (i % sw) * 4])
        .collect();
    let pattern: Vec<f32> = (0..sw * sh)
        .map(|i| (((i % sw) as f32 * 0.31).sin() * ((i / sw) as f32 * 0.17).cos()) * 0.5 + 0.5)
        .collect();
    let images = vec![
        ("dog".to_string(), GrayImage::new(sw, sh, small).unwrap()),
        (
            "pattern".to_string(),
            GrayImage::new(sw, sh, pattern).unwrap(),
        ),
    ];
    let a = int8::calibrate(&w, &images, 99.99).unwrap();
    let b = int8::calibrate(&w, &images, 99.99).unwrap();
    assert_eq!(
        serde_json::to_string(&a).unwrap(),
        serde_json::to_string(&b).unwrap()
    );
    a.check(Path::new("<calibrated>"), Arch::SpV1).unwrap();
    assert_eq!(a.images, vec!["dog", "pattern"]);
    assert_eq!(a.size, [sw, sh]);
    for l in &a.layers {
        // The clip value is positive and at most the largest value seen.
        let clip = 255.0 * l.out_scale;
        assert!(clip <= l.max * 1.0001 && clip > 0.0, "{l:?}");
    }
    // A lower percentile never gives a larger scale.
    let c = int8::calibrate(&w, &images, 99.0).unwrap();
    for (x, y) in c.layers.iter().zip(&a.layers) {
        assert!(x.out_scale <= y.out_scale, "{x:?} {y:?}");
    }
    assert!(int8::calibrate(&w, &images, 0.0).is_err());
    assert!(int8::calibrate(&w, &[], 99.99).is_err());
}
