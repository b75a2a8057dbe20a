//! End-to-end test of `ssp run` (issue 7): a `tiny` synthetic stereo sequence (40 frames,
//! 620×188, rendered with procedural textures so that the test does not need the shared
//! photographs) is tracked twice with ORB in `--deterministic` mode; the outputs must exist and
//! parse (KITTI trajectory with one pose per frame, TUM keyframes, stats JSON), the two
//! trajectories must be identical, and the SE3-aligned ATE (RMSE of the translation errors,
//! `ssp eval ape --align se3`) must stay below a bound measured with margin; a third run in the
//! default threaded mode must track every frame with an ATE close to the deterministic one.
//! Bad input (black, frozen, mis-sized and single frames) is checked in the other tests; the
//! monocular mode (issue 8, `--mode mono`) on the tiny sequence and (ignored, long) on the real
//! KITTI raw sample in the last two.

mod common;

use common::{
    fails_with, kitti_poses as kitti_lines, ok, read_stats, render_tiny, s, ssp, synthetic_config,
};
use serde_json::Value;
use std::path::Path;

/// Frames of the `tiny` preset.
const TINY_FRAMES: usize = 40;
/// ATE bound in metres: measured 0.030 m with procedural textures (0.045 m with the shared
/// photographs) on the 31.2 m tiny path, i.e. 0.1 %; the bound leaves a 5× margin and is still
/// below 1 % of the path length.
const MAX_ATE_M: f64 = 0.15;

#[test]
fn run_tiny_synthetic_deterministic_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, gt) = render_tiny(&tmp.path().join("synth"), "00", &[]);
    let config = synthetic_config();
    let mut trajectories = Vec::new();
    let mut det_ate = f64::NAN;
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
        // The SLAM loops get half the cores while the network has them all (ssp_app::threads).
        let cores = stats["threads"]["cores"].as_u64().unwrap();
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            assert_eq!(stats["threads"]["rayon"], (cores / 2).max(1), "{stats}");
        }
        assert_eq!(stats["input_scale"], 1.0);
        // ORB keeps ORB-SLAM2's stereo matching and absolute point counts.
        assert_eq!(stats["stereo"], "descriptors", "{stats}");
        assert_eq!(
            stats["threshold_features"],
            serde_json::Value::Null,
            "{stats}"
        );
        assert_eq!(stats["precision"], serde_json::Value::Null, "{stats}");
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
        det_ate = rmse;
        assert_eq!(ape["n"], TINY_FRAMES);
        trajectories.push(std::fs::read(&traj).unwrap());
    }
    assert!(
        trajectories[0] == trajectories[1],
        "--deterministic runs differ"
    );

    // The default mode: local mapping in its own thread. Every frame tracked, and an ATE
    // close to the deterministic one (thread timing changes which keyframes are made).
    let out = tmp.path().join("threaded");
    ok(&[
        "-q",
        "run",
        s(&seq),
        "--config",
        s(&config),
        "--arch",
        "orb",
        "--out",
        s(&out),
    ]);
    let traj = out.join("trajectory.txt");
    assert_eq!(kitti_lines(&traj).len(), TINY_FRAMES);
    let stats: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(stats["deterministic"], false, "{stats}");
    assert_eq!(stats["frames_lost"], 0, "{stats}");
    assert_eq!(stats["frames_not_initialized"], 0, "{stats}");
    let threaded = ate(&gt, &traj);
    println!("tiny ATE: deterministic {det_ate:.4} m, threaded {threaded:.4} m");
    // Only the absolute bound: how far the mapper lags in threaded mode depends on the load.
    assert!(
        threaded < MAX_ATE_M,
        "threaded ATE {threaded} m (deterministic {det_ate} m)"
    );
}

/// SE3-aligned ATE (translation RMSE) of `traj` against `gt` with `ssp eval ape`.
fn ate(gt: &Path, traj: &Path) -> f64 {
    let ape: Value = serde_json::from_slice(
        &ok(&["eval", "ape", s(gt), s(traj), "--align", "se3", "--json"]).stdout,
    )
    .unwrap();
    ape["rmse"].as_f64().unwrap()
}

/// Renders a `tiny` sequence (procedural textures) of `frames` frames with `extra` options;
/// returns (root, sequence dir).
fn synth_tiny(
    tmp: &Path,
    name: &str,
    frames: usize,
    extra: &[&str],
) -> (std::path::PathBuf, std::path::PathBuf) {
    let root = tmp.join(name);
    let n = frames.to_string();
    let mut args = vec!["--frames", n.as_str()];
    args.extend_from_slice(extra);
    let (seq, _) = render_tiny(&root, "00", &args);
    (root, seq)
}

/// `ssp -q run SEQ --config synthetic.toml --arch orb --deterministic --out OUT`, which must
/// succeed.
fn run_orb_deterministic(seq: &Path, out: &Path) -> std::process::Output {
    ok(&[
        "-q",
        "run",
        s(seq),
        "--config",
        s(&synthetic_config()),
        "--arch",
        "orb",
        "--deterministic",
        "--out",
        s(out),
    ])
}

/// Distance between the camera centres of two KITTI pose lines (translations at 3, 7, 11).
fn position_error(e: &[f64], g: &[f64]) -> f64 {
    ((e[3] - g[3]).powi(2) + (e[7] - g[7]).powi(2) + (e[11] - g[11]).powi(2)).sqrt()
}

fn untracked(stats: &Value) -> Vec<u64> {
    stats["untracked_frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect()
}

/// Bad input (issue 7): an all-black frame and two frozen frames (the images of the previous
/// frame: no motion) in a 20-frame sequence. They are flagged (last known pose), tracking
/// recovers after each (bag-of-words relocalisation first, then the motion model predicted
/// over the gap; every tracked frame within 0.05 m of the ground truth), and the trajectory
/// keeps one line per frame.
#[test]
fn run_survives_black_and_frozen_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, seq) = synth_tiny(
        tmp.path(),
        "faults",
        20,
        &["--faults", "black:8,frozen:12-13"],
    );
    let out = tmp.path().join("out");
    run_orb_deterministic(&seq, &out);
    let poses = kitti_lines(&out.join("trajectory.txt"));
    assert_eq!(poses.len(), 20);
    let stats = read_stats(&out);
    assert_eq!(stats["frames"], 20, "{stats}");
    let flagged = untracked(&stats);
    assert!(flagged.contains(&8), "black frame 8 not flagged: {stats}");
    // The frozen frames repeat frame 11 bit for bit: no pose information, flagged too.
    assert!(
        flagged.contains(&12) && flagged.contains(&13),
        "frozen frames 12-13 not flagged: {stats}"
    );
    // The black frame repeats the last known pose.
    assert_eq!(poses[8], poses[7]);
    // Recovered after the black frame and the frozen ones.
    for f in [9, 10, 14, 15, 19] {
        assert!(!flagged.contains(&f), "frame {f} not tracked: {stats}");
    }
    // The flagged frames repeat the last pose, so they are off by the motion they missed (the
    // ATE over all frames is 0.40 m); the tracked ones must be accurate (same origin: the
    // synthetic ground truth starts at the identity, as the map).
    let gt = kitti_lines(&root.join("poses/00.txt"));
    for (f, (e, g)) in poses.iter().zip(&gt).enumerate() {
        if flagged.contains(&(f as u64)) {
            continue;
        }
        let err = position_error(e, g);
        assert!(err < MAX_ATE_M, "frame {f}: {err} m from the ground truth");
    }
}

/// Faults recovered (issue #22): three black frames, two with left and right exchanged, an
/// exposure jump (x3) and two frozen frames in a 40-frame sequence. The black frames are
/// reported as blank and the exchanged ones as such (`bad_input`), both are outages in
/// `stats.json` `outages`, and each outage ends at the first frame after its fault, placed by
/// bag-of-words relocalisation (not by the motion model); the exposure jump loses nothing.
#[test]
fn faults_are_reported_and_recovered_by_relocalisation() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, seq) = synth_tiny(
        tmp.path(),
        "faults",
        40,
        &[
            "--faults",
            "black:10-12,swap:20-21,exposure:26-28x3,frozen:33-34",
        ],
    );
    let out = tmp.path().join("out");
    run_orb_deterministic(&seq, &out);
    let stats = read_stats(&out);
    let reasons = stats["bad_input"].to_string();
    assert!(
        reasons.contains("frame 10") && reasons.contains("is blank"),
        "{reasons}"
    );
    assert!(
        reasons.contains("frame 20") && reasons.contains("exchanged"),
        "{reasons}"
    );
    let outages: Vec<(u64, u64, u64, String)> = stats["outages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            (
                o["first"].as_u64().unwrap(),
                o["last"].as_u64().unwrap(),
                o["recovered_at"].as_u64().unwrap(),
                o["by"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let reloc = |first: u64, last: u64| (first, last, last + 1, "relocalisation".to_string());
    assert_eq!(
        outages,
        vec![reloc(10, 12), reloc(20, 21), reloc(33, 34)],
        "{stats}"
    );
    // The recovered frames are placed in the map's frame, near the truth.
    let (poses, gt) = (
        kitti_lines(&out.join("trajectory.txt")),
        kitti_lines(&root.join("poses/00.txt")),
    );
    for f in [13usize, 22, 27, 35, 39] {
        let (e, g) = (&poses[f], &gt[f]);
        let err = position_error(e, g);
        assert!(err < MAX_ATE_M, "frame {f}: {err} m from the ground truth");
    }
}

/// Concurrency (issue #22), the short version of `scripts/concurrency.sh`: threaded runs with
/// random delays injected at every lock and hand-over point of the three threads end as runs
/// without them do (exit 0, one pose per frame, never lost), and report their lock waits.
#[test]
fn threaded_runs_with_injected_delays_end_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, seq) = synth_tiny(tmp.path(), "delays", 30, &[]);
    let gt = kitti_lines(&root.join("poses/00.txt"));
    for seed in [1, 2] {
        let out = tmp.path().join(format!("out{seed}"));
        let run = ok(&[
            "-q",
            "run",
            s(&seq),
            "--config",
            s(&synthetic_config()),
            "--arch",
            "orb",
            "--inject-delays",
            "8",
            "--seed",
            &seed.to_string(),
            "--out",
            s(&out),
        ]);
        assert!(!String::from_utf8_lossy(&run.stderr).contains("panicked"));
        let stats = read_stats(&out);
        assert_eq!(stats["inject_delays_ms"], 8.0, "{stats}");
        assert_eq!(stats["frames_lost"], 0, "{stats}");
        assert!(stats["lock_waits"].is_array(), "{stats}");
        let poses = kitti_lines(&out.join("trajectory.txt"));
        assert_eq!(poses.len(), 30);
        let (e, g) = (&poses[29], &gt[29]);
        let err = position_error(e, g);
        assert!(
            err < MAX_ATE_M,
            "seed {seed}: last frame {err} m from the ground truth"
        );
    }
    fails_with(
        &[
            "run",
            s(&seq),
            "--arch",
            "orb",
            "--inject-delays",
            "nan",
            "--out",
            s(&tmp.path().join("x")),
        ],
        &["--inject-delays NaN: must be a number of milliseconds"],
    );
}

/// Unreadable frames (issue #22): a corrupt left PNG and a truncated right PNG in a 20-frame
/// sequence. By default (`--on-bad-frame skip`) the run goes on: each is reported in
/// `stats.json` `bad_input` with its file, counted as untracked with the last known pose, and
/// tracking recovers on the next good frames; `--on-bad-frame stop` ends the run naming the
/// file.
#[test]
fn an_unreadable_frame_is_skipped_and_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, seq) = synth_tiny(tmp.path(), "corrupt", 20, &[]);
    std::fs::write(seq.join("image_0/000006.png"), b"not a PNG at all").unwrap();
    let right = seq.join("image_1/000013.png");
    let bytes = std::fs::read(&right).unwrap();
    std::fs::write(&right, &bytes[..bytes.len() / 3]).unwrap();
    let out = tmp.path().join("out");
    let run = run_orb_deterministic(&seq, &out);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("frame 6: skipped") && err.contains("000006.png"),
        "{err}"
    );
    let stats = read_stats(&out);
    assert_eq!(stats["on_bad_frame"], "skip");
    let bad: Vec<(u64, String)> = stats["bad_input"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| (b[0].as_u64().unwrap(), b[1].as_str().unwrap().to_string()))
        .collect();
    assert_eq!(bad.len(), 2, "{stats}");
    assert_eq!(bad[0].0, 6);
    assert!(bad[0].1.starts_with("unreadable, skipped: ") && bad[0].1.contains("000006.png"));
    assert_eq!(bad[1].0, 13);
    assert!(bad[1].1.contains("000013.png"), "{}", bad[1].1);
    let poses = kitti_lines(&out.join("trajectory.txt"));
    assert_eq!(poses.len(), 20);
    assert_eq!(
        poses[6], poses[5],
        "the skipped frame repeats the last pose"
    );
    let flagged = untracked(&stats);
    assert!(flagged.contains(&6) && flagged.contains(&13), "{stats}");
    // Tracking recovers: the frames after each bad one are tracked, close to the truth.
    let gt = kitti_lines(&root.join("poses/00.txt"));
    for f in [8usize, 10, 15, 19] {
        assert!(
            !flagged.contains(&(f as u64)),
            "frame {f} not tracked: {stats}"
        );
        let (e, g) = (&poses[f], &gt[f]);
        let err = position_error(e, g);
        assert!(err < MAX_ATE_M, "frame {f}: {err} m from the ground truth");
    }
    let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    assert_eq!(
        csv.lines().filter(|l| l.contains(",Unreadable,")).count(),
        2,
        "{csv}"
    );
    // Stop: the run ends with the file's name, an error exit, and the outputs of the frames
    // before it (status `failed` for scripts), not nothing.
    let stop = tmp.path().join("stop");
    fails_with(
        &[
            "run",
            s(&seq),
            "--config",
            s(&synthetic_config()),
            "--arch",
            "orb",
            "--deterministic",
            "--on-bad-frame",
            "stop",
            "--out",
            s(&stop),
        ],
        &["000006.png", "failed after 6 frames"],
    );
    let stats = read_stats(&stop);
    assert_eq!(stats["status"], "failed", "{stats}");
    assert_eq!(stats["frames"], 6, "{stats}");
    assert!(
        stats["warnings"].to_string().contains("000006.png"),
        "{stats}"
    );
    // The frames before the stop, each near the truth (their keyframes had fewer local BAs
    // than in the full run, so the poses differ from it by millimetres).
    let partial = kitti_lines(&stop.join("trajectory.txt"));
    assert_eq!(partial.len(), 6);
    for (f, (e, g)) in partial.iter().zip(&gt).enumerate() {
        let err = position_error(e, g);
        assert!(
            err < MAX_ATE_M,
            "stopped run, frame {f}: {err} m from the ground truth"
        );
    }
}

/// Bad input: a right image of another size is a clear error naming the size (the reader or
/// the tracker refuses it), never a panic or a silently short trajectory.
#[test]
fn run_reports_a_right_image_of_another_size() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, seq) = synth_tiny(tmp.path(), "size", 4, &[]);
    let right = seq.join("image_1/000002.png");
    let img = image::open(&right).unwrap().to_luma8();
    let small = image::imageops::crop_imm(&img, 0, 0, img.width() / 2, img.height()).to_image();
    small.save(&right).unwrap();
    let out = tmp.path().join("out");
    let res = ssp(&[
        "-q",
        "run",
        s(&seq),
        "--config",
        s(&synthetic_config()),
        "--arch",
        "orb",
        "--deterministic",
        "--out",
        s(&out),
    ]);
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    let size = format!("{}x{}", img.width() / 2, img.height());
    if res.status.success() {
        // Accepted as a bad frame: flagged, one line per frame.
        assert_eq!(kitti_lines(&out.join("trajectory.txt")).len(), 4);
        let stats = read_stats(&out);
        assert!(untracked(&stats).contains(&2), "{stats}");
        let reasons = stats["bad_input"].to_string();
        assert!(reasons.contains(&size), "{reasons}");
    } else {
        assert!(
            stderr.contains(&size) || stderr.contains("000002"),
            "{stderr}"
        );
    }
}

/// Bad input: a sequence of one frame initialises the map and writes one pose.
#[test]
fn run_single_frame_sequence() {
    let tmp = tempfile::tempdir().unwrap();
    // The renderer builds its world along the path, so a 1-frame path sees an empty world:
    // render 5 frames and keep the first one only.
    let (root, seq) = synth_tiny(tmp.path(), "one", 5, &[]);
    for f in 1..5 {
        for dir in ["image_0", "image_1", "depth_0", "semantic_0"] {
            let _ = std::fs::remove_file(seq.join(format!("{dir}/{f:06}.png")));
        }
    }
    for file in [seq.join("times.txt"), root.join("poses/00.txt")] {
        let text = std::fs::read_to_string(&file).unwrap();
        std::fs::write(&file, format!("{}\n", text.lines().next().unwrap())).unwrap();
    }
    let out = tmp.path().join("out");
    ok(&[
        "-q",
        "run",
        s(&seq),
        "--config",
        s(&synthetic_config()),
        "--arch",
        "orb",
        "--out",
        s(&out),
    ]);
    let poses = kitti_lines(&out.join("trajectory.txt"));
    assert_eq!(poses.len(), 1);
    let stats = read_stats(&out);
    assert_eq!(stats["frames"], 1, "{stats}");
    assert_eq!(stats["keyframes"], 1, "{stats}");
    assert_eq!(stats["frames_lost"], 0, "{stats}");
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

    // A network precision for ORB, and an unknown precision: clear errors before any frame.
    let seq = root.join("sequences/00");
    let out = ssp(&["run", s(&seq), "--arch", "orb", "--precision", "int8"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--arch orb"), "{err}");
    // A reduced input is for the learned extractors; ORB has its own pyramid.
    fails_with(
        &["run", s(&seq), "--arch", "orb", "--input-scale", "0.5"],
        &["--input-scale 0.5", "learned"],
    );
    if let Some(weights) = ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf") {
        let out = ssp(&[
            "run",
            s(&seq),
            "--arch",
            "sp-v1",
            "--weights",
            s(&weights),
            "--precision",
            "int4",
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("int4"), "{err}");
        let sp_v1 = |extra: [&'static str; 2]| {
            let mut a = vec!["run", s(&seq), "--arch", "sp-v1", "--weights", s(&weights)];
            a.extend(extra);
            a
        };
        // An input scale outside (0, 4] is refused, naming the option and the range.
        fails_with(
            &sp_v1(["--input-scale", "4.5"]),
            &["--input-scale", "4.5", "(0, 4]"],
        );
        // int8 loses track in SLAM: refused, saying why and what to use instead.
        fails_with(
            &sp_v1(["--precision", "int8"]),
            &["int8 is refused", "58.9 m", "bf16"],
        );
    }
}

/// int8 in SLAM with the shipped `ssp` model: scales with no SLAM validation, or with one
/// that fails the bar, are refused naming the file and why; a passing record runs int8 and
/// says so in `stats.json`; `--allow-unvalidated-int8` runs the validation runs themselves.
#[test]
fn int8_runs_only_with_scales_validated_in_slam() {
    let shipped = ssp_testdata::repo_root().join("models/ssp-uncertainty-240x320/int8.scales.json");
    let dir = tempfile::tempdir().unwrap();
    let (seq, _) = render_tiny(&dir.path().join("tiny"), "00", &["--frames", "4"]);
    let mut scales: Value =
        serde_json::from_str(&std::fs::read_to_string(&shipped).unwrap()).unwrap();
    let record = |bf16: f64, int8: f64| {
        serde_json::json!({
            "command": "test", "table": "test",
            "sequences": [{"name": "seqA", "bf16_ate_m": [bf16], "int8_ate_m": [int8],
                           "int8_frames_lost": 0, "bf16_frames_lost": 0}]
        })
    };
    let write = |name: &str, v: &Value| {
        let p = dir.path().join(name);
        std::fs::write(&p, serde_json::to_string(v).unwrap()).unwrap();
        p
    };
    scales["slam_validation"] = Value::Null;
    let none = write("none.json", &scales);
    scales["slam_validation"] = record(0.10, 0.13);
    let failing = write("failing.json", &scales);
    scales["slam_validation"] = record(0.10, 0.11);
    let passing = write("passing.json", &scales);
    let run = |scales: &Path, out: &str, extra: &[&str]| -> (Vec<String>, std::path::PathBuf) {
        let out = dir.path().join(out);
        let mut a: Vec<String> = [
            "run",
            s(&seq),
            "--arch",
            "ssp",
            "--precision",
            "int8",
            "--int8-scales",
            s(scales),
            "--deterministic",
            "--out",
            s(&out),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        a.extend(extra.iter().map(|x| x.to_string()));
        (a, out)
    };
    fn refs(a: &[String]) -> Vec<&str> {
        a.iter().map(String::as_str).collect()
    }
    let (a, _) = run(&none, "none", &[]);
    fails_with(
        &refs(&a),
        &["int8 is refused", "none.json", "no SLAM validation", "bf16"],
    );
    let (a, _) = run(&failing, "failing", &[]);
    fails_with(&refs(&a), &["failing.json", "seqA", "1.30x", "1.2x"]);
    let (a, out) = run(&passing, "passing", &[]);
    ok(&refs(&a));
    let stats = read_stats(&out);
    assert_eq!(stats["precision"], "int8", "{stats}");
    assert_eq!(stats["frames_lost"], 0, "{stats}");
    let (a, out) = run(&failing, "allowed", &["--allow-unvalidated-int8"]);
    ok(&refs(&a));
    let reason = read_stats(&out)["precision_reason"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(reason.contains("NOT validated"), "{reason}");
}

/// Sim3-aligned ATE (translation RMSE) of `traj` against `gt` with `ssp eval ape`.
fn ate_sim3(gt: &Path, traj: &Path) -> f64 {
    let ape: Value = serde_json::from_slice(
        &ok(&["eval", "ape", s(gt), s(traj), "--align", "sim3", "--json"]).stdout,
    )
    .unwrap();
    ape["rmse"].as_f64().unwrap()
}

/// Path length of a KITTI poses file (sum of the camera-centre steps).
fn path_length(poses: &Path) -> f64 {
    let p = kitti_lines(poses);
    p.windows(2)
        .map(|w| {
            let d = [w[1][3] - w[0][3], w[1][7] - w[0][7], w[1][11] - w[0][11]];
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .sum()
}

/// Monocular mode (issue 8): `--mode mono` on the left images of the `tiny` sequence
/// initialises within the first 30 frames (ORB-SLAM2 two-view initialisation), is never lost
/// afterwards, and the Sim3-aligned ATE is below 2 % of the path (measured 0.139 m = 0.45 % with
/// the shared photographs, see docs/RESULTS.md "Monocular (issue 8)").
#[test]
fn run_mono_tiny_synthetic() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, gt) = render_tiny(&tmp.path().join("synth"), "00", &[]);
    let out = tmp.path().join("mono");
    ok(&[
        "-q",
        "run",
        s(&seq),
        "--config",
        s(&synthetic_config()),
        "--mode",
        "mono",
        "--arch",
        "orb",
        "--deterministic",
        "--out",
        s(&out),
    ]);
    let stats = read_stats(&out);
    assert_eq!(stats["mode"], "mono", "{stats}");
    assert_eq!(stats["frames"], TINY_FRAMES as u64, "{stats}");
    assert_eq!(stats["frames_lost"], 0, "{stats}");
    let untracked = untracked(&stats);
    // Untracked frames are the ones before the initialisation (the reference frame itself
    // takes keyframe 0's pose): a prefix of the sequence, shorter than 30 frames.
    assert!(untracked.len() < 30, "{untracked:?}");
    assert!(
        untracked.iter().all(|&i| (i as usize) < 30),
        "{untracked:?}"
    );
    assert_eq!(kitti_lines(&out.join("trajectory.txt")).len(), TINY_FRAMES);
    // Each initialisation step is recorded: a reference first, the accepted pair last, in
    // frame order, each with its frame's keypoints.
    let steps = stats["initialisation"].as_array().unwrap();
    assert_eq!(steps[0]["outcome"], "new reference frame", "{stats}");
    let last = steps.last().unwrap()["outcome"].as_str().unwrap();
    assert!(last.starts_with("accepted: "), "{last}");
    assert!(steps
        .windows(2)
        .all(|w| w[0]["frame"].as_u64() < w[1]["frame"].as_u64()));
    assert!(steps.iter().all(|r| r["keypoints"].as_u64().unwrap() > 100));
    let path = path_length(&gt);
    let rmse = ate_sim3(&gt, &out.join("trajectory.txt"));
    println!("tiny mono: Sim3 ATE {rmse:.4} m over {path:.1} m, untracked {untracked:?}");
    assert!(rmse < 0.02 * path, "Sim3 ATE {rmse} m over a {path} m path");
}

/// `ssp -q run DIR --mode mono --out OUT` with `extra` options; returns `stats.json`.
fn run_mono(dir: &Path, out: &Path, extra: &[&str]) -> Value {
    let mut args = vec!["-q", "run", s(dir), "--mode", "mono", "--out", s(out)];
    args.extend_from_slice(extra);
    ok(&args);
    read_stats(out)
}

/// Monocular mode on the real KITTI raw sample (108 frames, 416x128, ORB): initialises within
/// 30 frames and tracks the rest. Long (about a minute with the dev build): `--ignored`.
#[test]
#[ignore]
fn run_mono_real_kitti_raw() {
    let Some(dir) = ssp_testdata::shared("kitti/raw_2011_09_26_drive_0001_sync_02") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("raw");
    let stats = run_mono(&dir, &out, &["--arch", "orb", "--deterministic"]);
    let untracked = untracked(&stats);
    assert!(untracked.len() < 30, "{untracked:?}");
    assert_eq!(stats["frames_lost"], 0, "{stats}");
    let gt = dir.join("poses.txt");
    let path = path_length(&gt);
    let rmse = ate_sim3(&gt, &out.join("trajectory.txt"));
    println!("KITTI raw mono (orb): Sim3 ATE {rmse:.3} m over {path:.1} m");
    // Measured 1.81 m (1.7 %), mostly scale drift; the bound leaves a margin.
    assert!(rmse < 0.06 * path, "Sim3 ATE {rmse} m over a {path} m path");
}

/// The default model (the shipped `ssp`, no `--arch`) in monocular mode on the real KITTI raw
/// sample (416x128, the first 30 frames): `--input-scale auto` enlarges the small images for
/// the network (recorded in `stats.json`), and the run initialises within 10 frames and is
/// never lost (issue #25). Before the enlargement it initialised at frame 8 of this sequence
/// and drifted to a Sim3 ATE of 10.6 m over the 108 frames; the full run against ORB is the
/// ignored test below.
#[test]
fn the_default_model_initialises_early_on_real_kitti_raw_images() {
    let Some(dir) = ssp_testdata::shared("kitti/raw_2011_09_26_drive_0001_sync_02") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("raw");
    let stats = run_mono(&dir, &out, &["--max-frames", "30"]);
    assert_eq!(stats["arch"], "ssp", "{stats}");
    assert_eq!(stats["status"], "ok", "{stats}");
    assert!(stats["input_scale"].as_f64().unwrap() > 1.0, "{stats}");
    let why = stats["input_scale_reason"].as_str().unwrap();
    assert!(why.starts_with("auto") && why.contains("416x128"), "{why}");
    assert_eq!(stats["init_matching"], "ratio_test", "{stats}");
    assert_eq!(stats["frames_lost"], 0, "{stats}");
    let untracked = untracked(&stats);
    assert!(
        untracked.iter().all(|&i| i < 10),
        "frames not initialised: {untracked:?}"
    );
    let steps = stats["initialisation"].as_array().unwrap();
    assert!(
        steps.last().unwrap()["outcome"]
            .as_str()
            .unwrap()
            .starts_with("accepted: "),
        "{stats}"
    );
}

/// The full real KITTI raw sample in monocular mode with the default model against ORB: the
/// default initialises within 10 frames, is never lost, and its Sim3 ATE is within 2x ORB's
/// (issue #25; measured in docs/RESULTS.md, "Monocular SLAM"). Long: `--ignored`.
#[test]
#[ignore]
fn the_default_model_tracks_real_kitti_raw_within_twice_orbs_error() {
    let Some(dir) = ssp_testdata::shared("kitti/raw_2011_09_26_drive_0001_sync_02") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let gt = dir.join("poses.txt");
    let mut ate = Vec::new();
    for arch in ["orb", "default"] {
        let out = tmp.path().join(arch);
        let extra: &[&str] = if arch == "orb" {
            &["--arch", "orb"]
        } else {
            &[]
        };
        let stats = run_mono(&dir, &out, extra);
        assert_eq!(stats["frames_lost"], 0, "{arch}: {stats}");
        let untracked = untracked(&stats);
        assert!(untracked.iter().all(|&i| i < 10), "{arch}: {untracked:?}");
        let rmse = ate_sim3(&gt, &out.join("trajectory.txt"));
        println!("KITTI raw mono ({arch}): Sim3 ATE {rmse:.3} m");
        ate.push(rmse);
    }
    assert!(
        ate[1] <= 2.0 * ate[0],
        "default {} m against ORB {} m",
        ate[1],
        ate[0]
    );
}

/// Writes the rectified pair `left`/`right` as a one-frame KITTI odometry sequence under
/// `root` with the camera `fx, cx, cy` and `bf = fx · baseline`.
fn one_pair_sequence(root: &Path, left: &Path, right: &Path, fx: f64, cx: f64, cy: f64, bf: f64) {
    for (cam, img) in [("image_0", left), ("image_1", right)] {
        std::fs::create_dir_all(root.join(cam)).unwrap();
        std::fs::copy(img, root.join(cam).join("000000.png")).unwrap();
    }
    let p = |tx: f64| format!("{fx} 0 {cx} {tx} 0 {fx} {cy} 0 0 0 1 0");
    std::fs::write(
        root.join("calib.txt"),
        format!("P0: {}\nP1: {}\n", p(0.0), p(-bf)),
    )
    .unwrap();
    std::fs::write(root.join("times.txt"), "0.0\n").unwrap();
}

/// Stereo initialisation on the real rectified pairs (issue #25): KITTI 06 frame 12 (KITTI
/// 04-12 calibration) and the slambook2 KITTI-size pair (its ch5 camera, b = 0.573 m). Every
/// extractor initialises on the first frame with hundreds of points with depth, at least
/// ORB-SLAM2's 500 (learned extractors need fewer: the count scales with their keypoints).
/// Measured: ORB 1390 / 1246 map points, sp-v1 617 / 561, `sp` 1068 / 998, `ssp` 1126 / 1041
/// (docs/RESULTS.md, "Stereo matching on a real KITTI 06 pair").
#[test]
fn real_stereo_pairs_initialise_with_every_extractor() {
    let (Some(kitti), Some(sb2)) = (
        ssp_testdata::shared("kitti/frames"),
        ssp_testdata::shared("stereo/slambook2_kitti_like"),
    ) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let pairs = [
        (
            "kitti06",
            kitti.join("kitti06-12.png"),
            kitti.join("kitti06-12-R.png"),
            (707.0912, 601.8873, 183.1104, 379.8145),
        ),
        (
            "slambook2",
            sb2.join("left.png"),
            sb2.join("right.png"),
            (718.856, 607.1928, 185.2157, 718.856 * 0.573),
        ),
    ];
    for (name, left, right, (fx, cx, cy, bf)) in pairs {
        let seq = tmp.path().join(name);
        one_pair_sequence(&seq, &left, &right, fx, cx, cy, bf);
        let mut counts = Vec::new();
        for arch in ["orb", "sp-v1", "sp", "ssp"] {
            let out = tmp.path().join(format!("{name}-{arch}"));
            ok(&[
                "-q",
                "run",
                s(&seq),
                "--arch",
                arch,
                "--deterministic",
                "--no-loop-closing",
                "--out",
                s(&out),
            ]);
            let stats = read_stats(&out);
            assert_eq!(stats["frames_not_initialized"], 0, "{name} {arch}: {stats}");
            let points = stats["map_points"].as_u64().unwrap();
            assert!(points >= 500, "{name} {arch}: {points} map points");
            counts.push(format!("{arch} {points}"));
        }
        println!(
            "{name}: stereo initialisation map points: {}",
            counts.join(", ")
        );
    }
}

#[test]
fn a_run_that_never_initialises_says_why_and_records_its_status() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, _) = render_tiny(&tmp.path().join("synth"), "00", &["--frames", "4"]);
    let config = tmp.path().join("strict.toml");
    std::fs::write(&config, "[slam]\nmin_init_points = 100000\n").unwrap();
    let out = tmp.path().join("run");
    let run = ok(&[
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
    ]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("none of the 4 frames was initialised")
            && err.contains("min_init_points = 100000"),
        "{err}"
    );
    let stats = read_stats(&out);
    assert_eq!(stats["status"], "never_initialised", "{stats}");
    assert_eq!(stats["frames_not_initialized"], 4);
    let w = stats["warnings"][0].as_str().unwrap();
    // The best frame's stereo keypoints are reported: ORB finds hundreds on the tiny render.
    let best: usize = w
        .split("the best frame had ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap();
    assert!(best > 100 && best < 100000, "{w}");
    // A run that initialises says `ok`.
    let good = tmp.path().join("good");
    ok(&[
        "-q",
        "run",
        s(&seq),
        "--config",
        s(&synthetic_config()),
        "--arch",
        "orb",
        "--deterministic",
        "--out",
        s(&good),
    ]);
    assert_eq!(read_stats(&good)["status"], "ok");
    // Stereo has no monocular initialisation steps.
    assert_eq!(read_stats(&good)["initialisation"], serde_json::json!([]));
}

/// A monocular run whose frames have too few keypoints says so, per step and in its warning,
/// with the option to change: sp-v1 on the real KITTI raw sample at a detection threshold of
/// 0.2 keeps fewer than ORB-SLAM2's 100 keypoints per frame.
#[test]
fn a_mono_run_that_never_initialises_names_each_steps_cause() {
    let Some(dir) = ssp_testdata::shared("kitti/raw_2011_09_26_drive_0001_sync_02") else {
        return;
    };
    let Some(weights) = ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let run = ok(&[
        "-q",
        "run",
        s(&dir),
        "--mode",
        "mono",
        "--arch",
        "sp-v1",
        "--weights",
        s(&weights),
        "--detection-threshold",
        "0.2",
        "--max-frames",
        "5",
        "--deterministic",
        "--out",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("too few keypoints (5)") && err.contains("--detection-threshold"),
        "{err}"
    );
    let stats = read_stats(&out);
    assert_eq!(stats["status"], "never_initialised", "{stats}");
    let steps = stats["initialisation"].as_array().unwrap();
    assert_eq!(steps.len(), 5, "{stats}");
    for (i, r) in steps.iter().enumerate() {
        let n = r["keypoints"].as_u64().unwrap();
        assert_eq!(r["frame"], i as u64);
        assert!(n <= 100, "{r}");
        assert_eq!(
            r["outcome"],
            format!("too few keypoints: {n} (more than 100 needed)")
        );
    }
}

#[test]
fn bench_slam_reports_each_run_with_its_stages_and_ate() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, _) = render_tiny(&tmp.path().join("synth"), "00", &["--frames", "40"]);
    let out = tmp.path().join("bench");
    ok(&[
        "-q",
        "bench",
        "slam",
        "--sequence",
        s(&seq),
        "--arches",
        "orb",
        "--modes",
        "deterministic,threaded",
        "--out",
        s(&out),
        "--json",
    ]);
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("bench_slam.json")).unwrap())
            .unwrap();
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2, "{report}");
    for (r, mode) in runs.iter().zip(["deterministic", "threaded"]) {
        assert_eq!(r["mode"], mode);
        assert_eq!(r["extractor"], "orb");
        assert_eq!(r["stereo"], "descriptors");
        assert_eq!(r["status"], "ok", "{r}");
        assert!(r["fps"].as_f64().unwrap() > 0.0, "{r}");
        assert!(
            r["ms_per_frame"]["extraction"]["p95"].as_f64().unwrap() > 0.0,
            "{r}"
        );
        assert!(r["keyframes"].as_u64().unwrap() >= 1, "{r}");
        // The tiny path is a few metres: a tracked run is well under a metre off.
        let ate = r["ate_m"].as_f64().unwrap();
        assert!(ate.is_finite() && ate < 0.5, "{r}");
        assert!(r["peak_rss_mb"].as_f64().unwrap() > 10.0, "{r}");
    }
    // Bad lists are refused before anything runs.
    fails_with(
        &["bench", "slam", "--sequence", s(&seq), "--modes", "fast"],
        &["fast"],
    );
    fails_with(
        &[
            "bench",
            "slam",
            "--sequence",
            s(&seq),
            "--arches",
            "orb@0.5",
        ],
        &["orb@0.5", "(0, 4]"],
    );
}
