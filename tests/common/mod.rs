//! Set-up shared by the `ssp` process tests (run_cli, workflow, rerun_cli): running the binary,
//! rendering `tiny` synthetic stereo sequences with procedural textures (no shared photographs
//! needed), and parsing KITTI trajectories.
// Each test binary uses its own subset of these helpers.
#![allow(dead_code)]

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs `ssp` with `args`.
pub fn ssp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ssp"))
        .args(args)
        .output()
        .unwrap()
}

/// Runs `ssp` and asserts success (the failure message shows its stderr).
pub fn ok(args: &[&str]) -> Output {
    let out = ssp(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs `ssp` and asserts a clean failure whose stderr holds every needle.
pub fn fails_with(args: &[&str], needles: &[&str]) {
    let out = ssp(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} should fail");
    for n in needles {
        assert!(err.contains(n), "{args:?}: '{n}' not in: {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The JSON an `ssp … --json` command printed.
pub fn json(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

/// `stats.json` of a run folder.
pub fn read_stats(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("stats.json")).unwrap()).unwrap()
}

/// The project's configuration of the synthetic sequences.
pub fn synthetic_config() -> PathBuf {
    ssp_testdata::repo_root().join("configs/synthetic.toml")
}

/// Renders the `tiny` preset (procedural textures) as ROOT/sequences/SEQ with the extra
/// `ssp synth` options `extra` (`--frames`, `--start`, `--seed`, `--faults`, …); returns the
/// sequence folder and its ground-truth poses file.
pub fn render_tiny(root: &Path, seq: &str, extra: &[&str]) -> (PathBuf, PathBuf) {
    let mut args = vec![
        "-q",
        "synth",
        "--preset",
        "tiny",
        "--procedural-textures",
        "--out",
        s(root),
        "--seq",
        seq,
    ];
    args.extend_from_slice(extra);
    ok(&args);
    (
        root.join("sequences").join(seq),
        root.join("poses").join(format!("{seq}.txt")),
    )
}

/// Parses a KITTI trajectory: 12 finite numbers per line.
pub fn kitti_poses(path: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            assert_eq!(v.len(), 12, "{}: {l}", path.display());
            assert!(v.iter().all(|x| x.is_finite()), "{}: {l}", path.display());
            v
        })
        .collect()
}
