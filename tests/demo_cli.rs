//! `ssp demo` end to end on a short render (the `tiny` preset: the `loop`'s first frames are a
//! straight line, on which the SE3 alignment of the evaluation is degenerate): the README's first command writes every output it
//! promises, with the default model taken from the models folder it names, and bad options are
//! clear errors.

mod common;

use common::{fails_with, ok, s};

#[test]
fn a_short_demo_writes_its_outputs_and_names_its_models() {
    let Some(shared) = ssp_testdata::shared("photos") else {
        return;
    };
    let shared = shared.parent().unwrap().to_path_buf();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo-out");
    let models = ssp_testdata::repo_root().join("models");
    ok(&[
        "-q",
        "demo",
        "--out",
        s(&out),
        "--shared",
        s(&shared),
        "--preset",
        "tiny",
        "--stride",
        "1",
        "--frames",
        "16",
        "--models",
        s(&models),
    ]);
    for f in [
        "trajectory.txt",
        "keyframes.txt",
        "stats.json",
        "ape_rpe.json",
        "trajectory.png",
        "map.sspmap",
        "summary.json",
        "keypoints_orb.png",
        "keypoints_ssp.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 16);
    assert_eq!(summary["model"]["arch"], "ssp");
    assert_eq!(summary["registry"]["origin"], "command_line");
    assert!(summary["ate_rmse_m"].as_f64().unwrap().is_finite());
    let stats = common::read_stats(&out);
    assert_eq!(stats["registry"]["models"], s(&models));
    // The default path: precision auto (bf16 where the CPU has bfloat16 units), recorded; the
    // learned keypoints' scaled thresholds initialise from the first frame without a tuned
    // config.
    let cpu = ssp_features::precision::CpuFeatures::detect();
    let expected = if cpu.has_bf16() { "bf16" } else { "f32" };
    assert_eq!(summary["precision"], expected, "{summary}");
    assert_eq!(stats["precision"], expected, "{stats}");
    assert_eq!(stats["threshold_features"], 2000, "{stats}");
    assert_eq!(stats["frames_not_initialized"], 0, "{stats}");
    assert_eq!(stats["status"], "ok", "{stats}");
    assert_eq!(stats["deterministic"], false);
    // One network pass per stereo frame: the right image by correlation along the row.
    assert_eq!(stats["stereo"], "rows", "{stats}");
    // A second demo in the same folder reuses the complete render.
    ok(&[
        "-q",
        "demo",
        "--out",
        s(&out),
        "--shared",
        s(&shared),
        "--frames",
        "12",
    ]);
}

#[test]
fn a_models_folder_that_is_not_there_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-models");
    fails_with(
        &[
            "demo",
            "--out",
            s(&tmp.path().join("o")),
            "--models",
            s(&missing),
        ],
        &["--models", "no-models"],
    );
}
