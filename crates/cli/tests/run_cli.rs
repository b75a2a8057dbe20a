//! End-to-end test of `ssp run` (issue 7): a `tiny` synthetic stereo sequence (40 frames,
//! 620×188, rendered with procedural textures so that the test does not need the shared
//! photographs) is tracked twice with ORB in `--deterministic` mode; the outputs must exist and
//! parse (KITTI trajectory with one pose per frame, TUM keyframes, stats JSON), the two
//! trajectories must be identical, and the SE3-aligned ATE (RMSE of the translation errors,
//! `ssp eval ape --align se3`) must stay below a bound measured with margin.

use serde_json::Value;
use std::path::Path;
use std::process::{Command, Output};

/// Frames of the `tiny` preset.
const TINY_FRAMES: usize = 40;
/// ATE bound in metres: measured 0.030 m with procedural textures (0.045 m with the shared
/// photographs) on the 31.2 m tiny path, i.e. 0.1 %; the bound leaves a 5× margin and is still
/// below 1 % of the path length.
const MAX_ATE_M: f64 = 0.15;

fn ssp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ssp"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> Output {
    let out = ssp(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Parses a KITTI trajectory: 12 finite numbers per line.
fn kitti_lines(path: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            assert_eq!(v.len(), 12, "{}: {l}", path.display());
            assert!(v.iter().all(|x| x.is_finite()));
            v
        })
        .collect()
}

#[test]
fn run_tiny_synthetic_deterministic_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("synth");
    ok(&[
        "-q",
        "synth",
        "--preset",
        "tiny",
        "--procedural-textures",
        "--out",
        s(&root),
        "--seq",
        "00",
    ]);
    let seq = root.join("sequences/00");
    let gt = root.join("poses/00.txt");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/synthetic.toml");
    let mut trajectories = Vec::new();
    for run in ["a", "b"] {
        let out = tmp.path().join(run);
        ok(&[
            "-q",
            "run",
            s(&seq),
            "--config",
            s(&config),
            "--arch",
            "orb",
            "--deterministic",
            "--seed",
            "7",
            "--out",
            s(&out),
        ]);
        let traj = out.join("trajectory.txt");
        let poses = kitti_lines(&traj);
        assert_eq!(poses.len(), TINY_FRAMES);
        // The first frame initialises the map at the world origin.
        let identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        for (a, b) in poses[0].iter().zip(identity) {
            assert!((a - b).abs() < 1e-9, "first pose {:?}", poses[0]);
        }

        let kf_text = std::fs::read_to_string(out.join("keyframes.txt")).unwrap();
        let times: Vec<f64> = std::fs::read_to_string(seq.join("times.txt"))
            .unwrap()
            .lines()
            .map(|l| l.trim().parse().unwrap())
            .collect();
        let mut n_kf = 0;
        for l in kf_text.lines().filter(|l| !l.starts_with('#')) {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            assert_eq!(v.len(), 8, "TUM line {l}");
            assert!(
                times.iter().any(|t| (t - v[0]).abs() < 1e-6),
                "keyframe time {} not in times.txt",
                v[0]
            );
            n_kf += 1;
        }

        let stats: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("stats.json")).unwrap())
                .unwrap();
        assert_eq!(stats["frames"], TINY_FRAMES);
        assert_eq!(stats["frames_lost"], 0, "{stats}");
        assert_eq!(stats["frames_not_initialized"], 0, "{stats}");
        assert_eq!(stats["keyframes"].as_u64().unwrap() as usize, n_kf);
        assert!(n_kf >= 2, "{n_kf} keyframes");
        assert!(stats["map_points"].as_u64().unwrap() > 500, "{stats}");
        for comp in ["extraction", "stereo", "tracking", "local_map", "local_ba"] {
            let mean = stats["ms"][comp]["mean"].as_f64().unwrap();
            assert!(mean.is_finite() && mean >= 0.0, "{comp}: {mean}");
        }
        assert!(stats["ms"]["extraction"]["median"].as_f64().unwrap() > 0.0);

        let ape: Value = serde_json::from_slice(
            &ok(&["eval", "ape", s(&gt), s(&traj), "--align", "se3", "--json"]).stdout,
        )
        .unwrap();
        let rmse = ape["rmse"].as_f64().unwrap();
        assert!(rmse < MAX_ATE_M, "ATE {rmse} m ≥ {MAX_ATE_M} m");
        assert_eq!(ape["n"], TINY_FRAMES);
        trajectories.push(std::fs::read(&traj).unwrap());
    }
    assert!(
        trajectories[0] == trajectories[1],
        "--deterministic runs differ"
    );
}

#[test]
fn run_rejects_missing_sequence_and_bad_config() {
    let tmp = tempfile::tempdir().unwrap();
    let out = ssp(&["run", s(&tmp.path().join("nope")), "--arch", "orb"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nope"), "{err}");

    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[camera]\nfx = \"wide\"\n").unwrap();
    let root = tmp.path().join("synth");
    ok(&[
        "-q",
        "synth",
        "--preset",
        "tiny",
        "--procedural-textures",
        "--frames",
        "2",
        "--out",
        s(&root),
        "--seq",
        "00",
    ]);
    let out = ssp(&[
        "run",
        s(&root.join("sequences/00")),
        "--config",
        s(&bad),
        "--arch",
        "orb",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml"), "{err}");
}
