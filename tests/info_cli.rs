//! End-to-end tests of `ssp info` and `ssp --version`.

use std::path::PathBuf;
use std::process::Command;

fn ssp() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ssp"))
}

fn shared(rel: &str) -> Option<PathBuf> {
    ssp_testdata::shared(rel)
}

#[test]
fn version_prints_the_crate_version() {
    let out = ssp().arg("--version").output().unwrap();
    assert!(out.status.success());
    let s = String::from_utf8(out.stdout).unwrap();
    assert_eq!(s.trim(), format!("ssp {}", env!("CARGO_PKG_VERSION")));
}

#[test]
fn info_on_shared_kitti_raw_sequence() {
    let Some(dir) = shared("kitti/raw_2011_09_26_drive_0001_sync_02") else {
        return;
    };
    let out = ssp().arg("info").arg(&dir).arg("--json").output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"], 108);
    assert_eq!(v["width"], 416);
    assert_eq!(v["height"], 128);
    assert_eq!(v["stereo"], false);
    assert_eq!(v["ground_truth"], true);
    assert!((v["fx"].as_f64().unwrap() - 241.674463).abs() < 1e-5);
    assert!((v["duration_s"].as_f64().unwrap() - 10.7).abs() < 1e-9);
    // The drive covers roughly 1.4 m per frame over 107 steps.
    let len = v["path_length_m"].as_f64().unwrap();
    assert!(len > 50.0 && len < 250.0, "{len}");
    let table = ssp().arg("info").arg(&dir).output().unwrap();
    assert!(String::from_utf8_lossy(&table.stdout).contains("monocular"));
}

#[test]
fn info_on_kitti_odometry_layout() {
    let tmp = tempfile::tempdir().unwrap();
    let seq = tmp.path().join("dataset/sequences/03");
    std::fs::create_dir_all(seq.join("image_0")).unwrap();
    std::fs::create_dir_all(seq.join("image_1")).unwrap();
    std::fs::create_dir_all(tmp.path().join("dataset/poses")).unwrap();
    let img = image::GrayImage::from_fn(96, 32, |x, y| image::Luma([((x ^ y) % 256) as u8]));
    let mut poses = String::new();
    let mut times = String::new();
    for i in 0..6 {
        img.save(seq.join(format!("image_0/{i:06}.png"))).unwrap();
        img.save(seq.join(format!("image_1/{i:06}.png"))).unwrap();
        poses.push_str(&format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", i as f64 * 0.5));
        times.push_str(&format!("{:e}\n", i as f64 * 0.1));
    }
    // KITTI 03's calibration (P1[0,3] = −fx · b).
    std::fs::write(
        seq.join("calib.txt"),
        "P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n\
         P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n",
    )
    .unwrap();
    std::fs::write(seq.join("times.txt"), times).unwrap();
    std::fs::write(tmp.path().join("dataset/poses/03.txt"), poses).unwrap();
    let out = ssp().arg("info").arg(&seq).arg("--json").output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"], 6);
    assert_eq!(v["stereo"], true);
    assert!((v["baseline"].as_f64().unwrap() - 387.5744 / 721.5377).abs() < 1e-9);
    assert!((v["path_length_m"].as_f64().unwrap() - 2.5).abs() < 1e-9);

    // A broken calibration is a clear error naming the file and line, with a failure exit code.
    std::fs::write(seq.join("calib.txt"), "P0: 1 2 3\n").unwrap();
    let out = ssp().arg("info").arg(&seq).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("calib.txt:1") && err.contains("expected 12 numbers"),
        "{err}"
    );
}
