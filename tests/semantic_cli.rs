//! The semantic head at work (issue #21): `ssp eval semantic` on CamVid's real labels,
//! `ssp extract --semantic-out`, and the SLAM semantic filter (`--semantic-filter`): the
//! keypoints it removes, the map's classes, and the warning for a model without a head.

mod common;

use common::{fails_with, json, ok, read_stats, render_tiny, s, ssp, synthetic_config};
use std::path::Path;

/// Copies the first `n` CamVid validation images and their labels into `dir/images` and
/// `dir/labels`; `None` without the shared data.
fn camvid_subset(dir: &Path, n: usize) -> Option<(std::path::PathBuf, std::path::PathBuf)> {
    let val = ssp_testdata::shared("camvid/val")?;
    let annot = ssp_testdata::shared("camvid/valannot")?;
    let (images, labels) = (dir.join("images"), dir.join("labels"));
    std::fs::create_dir_all(&images).unwrap();
    std::fs::create_dir_all(&labels).unwrap();
    let mut names: Vec<_> = std::fs::read_dir(&val)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    names.sort();
    for name in names.into_iter().take(n) {
        std::fs::copy(val.join(&name), images.join(&name)).unwrap();
        std::fs::copy(annot.join(&name), labels.join(&name)).unwrap();
    }
    Some((images, labels))
}

#[test]
fn eval_semantic_scores_the_shipped_model_on_real_camvid_labels() {
    let tmp = tempfile::tempdir().unwrap();
    let Some((images, labels)) = camvid_subset(tmp.path(), 4) else {
        return;
    };
    let preds = tmp.path().join("pred");
    let out = ok(&[
        "eval",
        "semantic",
        "--images",
        s(&images),
        "--labels",
        s(&labels),
        "--input-scale",
        "0.6667",
        "--predictions",
        s(&preds),
        "--json",
    ]);
    let v = json(&out);
    assert_eq!(v["images"], 4, "{v}");
    let classes = v["classes"].as_array().unwrap();
    assert_eq!(classes.len(), 11);
    let iou = |name: &str| {
        classes
            .iter()
            .find(|c| c["name"] == name)
            .and_then(|c| c["iou"].as_f64())
            .unwrap()
    };
    // The shipped model was trained on CamVid's training split at 320x240: the large classes
    // are segmented well (101 validation frames: sky 0.91, road 0.86, docs/RESULTS.md).
    assert!(iou("Sky") > 0.7, "{v}");
    assert!(iou("Road") > 0.7, "{v}");
    let miou = v["miou"].as_f64().unwrap();
    assert!((0.2..0.9).contains(&miou), "{v}");
    // The mean is the mean of the defined classes' IoU.
    let defined: Vec<f64> = classes.iter().filter_map(|c| c["iou"].as_f64()).collect();
    let mean = defined.iter().sum::<f64>() / defined.len() as f64;
    assert!((mean - miou).abs() < 1e-9);
    assert_eq!(
        v["union"]["classes"],
        serde_json::json!(["Car", "Pedestrian", "Bicyclist"])
    );
    assert_eq!(v["per_image"].as_array().unwrap().len(), 4);
    // Each labelled pixel counted once: the labels' non-void pixels.
    let mut labelled = 0u64;
    for e in std::fs::read_dir(&labels).unwrap() {
        let l = image::open(e.unwrap().path()).unwrap().to_luma8();
        labelled += l.pixels().filter(|p| p.0[0] != 11).count() as u64;
    }
    assert_eq!(v["pixels"].as_u64().unwrap(), labelled);
    // Predictions: class ids at the labels' size, and a coloured copy.
    let first = std::fs::read_dir(&images)
        .unwrap()
        .map(|e| e.unwrap().path())
        .min()
        .unwrap();
    let stem = first.file_stem().unwrap().to_str().unwrap();
    let ids = image::open(preds.join(format!("{stem}.png"))).unwrap();
    assert_eq!((ids.width(), ids.height()), (480, 360));
    assert!(ids.as_luma8().unwrap().pixels().all(|p| p.0[0] < 11));
    let colour = image::open(preds.join(format!("{stem}_colour.png"))).unwrap();
    assert!(colour.as_rgb8().is_some());
}

#[test]
fn eval_semantic_names_bad_labels() {
    let tmp = tempfile::tempdir().unwrap();
    let Some((images, labels)) = camvid_subset(tmp.path(), 1) else {
        return;
    };
    let name = std::fs::read_dir(&labels)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let mut l = image::open(&name).unwrap().to_luma8();
    l.put_pixel(7, 3, image::Luma([200]));
    l.save(&name).unwrap();
    let args = [
        "eval",
        "semantic",
        "--images",
        s(&images),
        "--labels",
        s(&labels),
    ];
    fails_with(&args, &[s(&name), "pixel (7, 3) has label 200"]);
    // An image without its label file.
    std::fs::remove_file(&name).unwrap();
    fails_with(&args, &["has no label image", s(&name)]);
    // A colour-coded label image.
    image::RgbImage::new(480, 360).save(&name).unwrap();
    fails_with(&args, &["one channel of class ids"]);
}

#[test]
fn extract_writes_the_label_map_and_its_colours() {
    let Some(img) = ssp_testdata::shared("camvid/val/0016E5_07959.png") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("labels.png");
    let printed = ok(&[
        "extract",
        s(&img),
        "--arch",
        "ssp",
        "--weights",
        s(&ssp_testdata::repo_root().join("models/ssp-uncertainty-240x320/ssp.safetensors")),
        "--semantic",
        "--semantic-out",
        s(&out),
    ]);
    let text = String::from_utf8_lossy(&printed.stdout);
    assert!(text.contains("% of pixels, % of keypoints"), "{text}");
    assert!(text.contains("Road"), "{text}");
    let ids = image::open(&out).unwrap().to_luma8();
    assert_eq!(ids.dimensions(), (480, 360));
    let colour = image::open(tmp.path().join("labels_colour.png"))
        .unwrap()
        .to_rgb8();
    // Each pixel's colour is its class's.
    for (p, c) in ids.pixels().zip(colour.pixels()).step_by(997) {
        assert_eq!(c.0, ssp_synth::CLASS_COLOURS[usize::from(p.0[0])]);
    }
    // --semantic-out needs --semantic.
    fails_with(
        &["extract", s(&img), "--semantic-out", s(&out)],
        &["--semantic"],
    );
}

/// Every keypoint class of a saved map's keyframes.
fn map_classes(map: &Path) -> Vec<Option<u16>> {
    let (_, m) = ssp_slam::map_io::load(map).unwrap();
    m.keyframes()
        .flat_map(|kf| kf.features.keypoints.iter().map(|k| k.class))
        .collect()
}

#[test]
fn the_semantic_filter_removes_exactly_the_movable_classes() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, _) = render_tiny(&tmp.path().join("r"), "00", &["--frames", "12"]);
    let config = synthetic_config();
    let run = |name: &str, extra: &[&str]| {
        let out = tmp.path().join(name);
        let map = out.join("map.sspmap");
        let mut args = vec![
            "-q",
            "run",
            s(&seq),
            "--config",
            s(&config),
            "--deterministic",
            "--out",
            s(&out),
            "--save-map",
            s(&map),
        ];
        args.extend_from_slice(extra);
        ok(&args);
        (read_stats(&out), map_classes(&map), map)
    };
    // The default model (ssp) filters by default.
    let (stats, classes, map) = run("dynamic", &[]);
    let f = &stats["semantic_filter"];
    assert_eq!(f["active"], true, "{f}");
    assert_eq!(f["requested"], serde_json::Value::Null);
    assert_eq!(
        f["classes"],
        serde_json::json!(["Car", "Pedestrian", "Bicyclist"])
    );
    assert!(f["keypoints_removed"].as_u64().unwrap() > 0, "{f}");
    // The map file keeps every keypoint's class, and none is movable.
    assert!(!classes.is_empty());
    assert!(
        classes.iter().all(|c| matches!(c, Some(c) if *c < 8)),
        "{classes:?}"
    );
    // Map points have a class (the majority of their observations).
    let (_, m) = ssp_slam::map_io::load(&map).unwrap();
    let points: Vec<_> = m.map_points().collect();
    assert!(!points.is_empty());
    assert!(points
        .iter()
        .all(|p| m.point_class(p).is_some_and(|c| c < 8)));
    // Exactly the movable keypoints went: the first keyframe (frame 0) holds the keypoints
    // `ssp extract` finds on frame 0 at the run's settings (the model's threshold 0.001, the
    // config's 2000 features), less those of classes 8, 9, 10, in the same order.
    let frame0 = seq.join("image_0/000000.png");
    let weights = ssp_testdata::repo_root().join("models/ssp-uncertainty-240x320/ssp.safetensors");
    let extracted = json(&ok(&[
        "extract",
        s(&frame0),
        "--arch",
        "ssp",
        "--weights",
        s(&weights),
        "--threshold",
        "0.001",
        "--top-k",
        "2000",
        "--semantic",
        "--json",
    ]));
    let all: Vec<(f64, f64, u64)> = extracted["keypoints"]
        .as_array()
        .unwrap()
        .iter()
        .zip(extracted["classes"].as_array().unwrap())
        .map(|(k, c)| {
            (
                k[0].as_f64().unwrap(),
                k[1].as_f64().unwrap(),
                c.as_u64().unwrap(),
            )
        })
        .collect();
    let movable = all.iter().filter(|k| (8..=10).contains(&k.2)).count();
    assert!(movable > 0, "no movable keypoint on frame 0");
    let (_, m) = ssp_slam::map_io::load(&map).unwrap();
    let kf0 = m.keyframes().next().unwrap();
    let kept: Vec<(f64, f64)> = kf0
        .features
        .keypoints
        .iter()
        .map(|k| (f64::from(k.x), f64::from(k.y)))
        .collect();
    let expected: Vec<(f64, f64)> = all.iter().filter(|k| k.2 < 8).map(|k| (k.0, k.1)).collect();
    assert_eq!(kept.len(), expected.len());
    for (a, b) in kept.iter().zip(&expected) {
        assert!(
            (a.0 - b.0).abs() < 1e-3 && (a.1 - b.1).abs() < 1e-3,
            "{a:?} vs {b:?}"
        );
    }
    // Off: every keypoint kept, and the semantic head not run (no classes, no cost).
    let (stats, classes, map) = run("off", &["--semantic-filter", "off"]);
    let f = &stats["semantic_filter"];
    assert_eq!(
        (f["active"].clone(), f["keypoints_removed"].clone()),
        (false.into(), 0.into())
    );
    assert!(classes.iter().all(Option::is_none));
    let (_, m) = ssp_slam::map_io::load(&map).unwrap();
    assert_eq!(
        m.keyframes().next().unwrap().features.keypoints.len(),
        all.len()
    );
}

#[test]
fn a_dynamic_filter_without_a_semantic_head_says_so_once() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, _) = render_tiny(&tmp.path().join("r"), "00", &["--frames", "4"]);
    let out = tmp.path().join("orb");
    // Asked for in the config's [slam] table.
    let cfg = tmp.path().join("dyn.toml");
    let text = std::fs::read_to_string(synthetic_config()).unwrap();
    std::fs::write(
        &cfg,
        text.replace("[slam]\n", "[slam]\nsemantic_filter = \"dynamic\"\n"),
    )
    .unwrap();
    let printed = ssp(&[
        "-q",
        "run",
        s(&seq),
        "--config",
        s(&cfg),
        "--arch",
        "orb",
        "--deterministic",
        "--out",
        s(&out),
    ]);
    assert!(printed.status.success());
    let err = String::from_utf8_lossy(&printed.stderr);
    let needle = "needs a model with a semantic head";
    assert_eq!(err.matches(needle).count(), 1, "{err}");
    let stats = read_stats(&out);
    let f = &stats["semantic_filter"];
    assert_eq!(f["requested"], "dynamic");
    assert_eq!(f["active"], false);
    let warnings = stats["warnings"].as_array().unwrap();
    assert_eq!(
        warnings
            .iter()
            .filter(|w| w.as_str().unwrap().contains(needle))
            .count(),
        1,
        "{stats}"
    );
    assert_eq!(stats["status"], "ok");
}
