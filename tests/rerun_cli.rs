//! Rerun recordings (issue 10, `rerun` feature): `ssp run --rerun` and `ssp view` write `.rrd`
//! files that the pinned Rerun CLI (0.36.3) verifies with `rerun rrd verify`. The CLI is looked
//! up in `$SSP_RERUN`, then `~/.cache/ssp-slam/bin/rerun` (scripts/setup-rerun.sh), then `PATH`;
//! without it the verification is skipped with a message (CI installs it).
#![cfg(feature = "rerun")]

mod common;

use common::{ok as ssp, render_tiny, s, synthetic_config};
use std::path::{Path, PathBuf};
use std::process::Command;

fn rerun_cli() -> Option<PathBuf> {
    let candidates = std::env::var_os("SSP_RERUN")
        .map(PathBuf::from)
        .into_iter()
        .chain(std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/ssp-slam/bin/rerun")))
        .chain(std::env::var_os("PATH").into_iter().flat_map(|p| {
            std::env::split_paths(&p)
                .map(|d| d.join("rerun"))
                .collect::<Vec<_>>()
        }));
    for c in candidates {
        if c.is_file() {
            return Some(c);
        }
    }
    eprintln!("skipping `rerun rrd verify`: no rerun CLI (install it with scripts/setup-rerun.sh)");
    None
}

fn verify(rrd: &Path) {
    let meta = std::fs::metadata(rrd).unwrap();
    assert!(meta.len() > 1000, "{}: {} bytes", rrd.display(), meta.len());
    let Some(cli) = rerun_cli() else { return };
    let out = Command::new(&cli)
        .args(["rrd", "verify", s(rrd)])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "rerun rrd verify {}: {}{}",
        rrd.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn run_and_view_recordings_verify() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, _) = render_tiny(&tmp.path().join("synth"), "00", &["--frames", "10"]);
    let out = tmp.path().join("run");
    let rrd = tmp.path().join("run.rrd");
    let config = synthetic_config();
    ssp(&[
        "-q",
        "run",
        s(&seq),
        "--config",
        s(&config),
        "--arch",
        "orb",
        "--deterministic",
        "--out",
        s(&out),
        "--rerun",
        s(&rrd),
        "--save-map",
        s(&out.join("map.sspmap")),
    ]);
    verify(&rrd);
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(stats["recording"], s(&rrd));

    // `ssp view` on the finished run (default output RUN_DIR/view.rrd), with the saved map.
    ssp(&["-q", "view", s(&out)]);
    verify(&out.join("view.rrd"));
}
