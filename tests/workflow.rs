//! End-to-end tests of the user's workflow (issue 10) on `tiny` synthetic stereo sequences
//! rendered with procedural textures: `ssp run` with ORB and with the default learned model,
//! evaluation, map saving (and the clear errors of loading a foreign or corrupt map), reloading
//! the map in localisation-only and continue-mapping modes (first frame relocalised in it), and
//! `ssp experiment` whose table must equal `ssp eval compare` on the same runs.

mod common;

use common::{fails_with, json, kitti_poses, ok, render_tiny, s, synthetic_config as config};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Frames of the sequences rendered here (short: the learned model runs on the CPU).
const FRAMES: usize = 16;
/// ATE bound (SE3-aligned RMSE, metres) on the 16-frame tiny path (≈ 12 m): 1 % of the path.
/// Measured: see docs/RESULTS.md (issue 10 section).
const MAX_ATE_M: f64 = 0.12;

/// Magic Leap's weights in the shared data (the default model while no ssp model is shipped).
fn shared_weights() -> Option<PathBuf> {
    ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf")
}

/// `configs/synthetic.toml` with another `[slam]` / `[orb]` value, written to `dir/name`.
fn config_with(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    let text = std::fs::read_to_string(config()).unwrap();
    assert!(text.contains(from), "{from}");
    let p = dir.join(name);
    std::fs::write(&p, text.replace(from, to)).unwrap();
    p
}

/// Renders `tiny` (procedural textures) as ROOT/sequences/SEQ: `frames` frames from pose
/// `start` of the preset's path.
fn render(root: &Path, seq: &str, seed: u64, start: usize, frames: usize) -> (PathBuf, PathBuf) {
    let (start, frames, seed) = (start.to_string(), frames.to_string(), seed.to_string());
    render_tiny(
        root,
        seq,
        &["--start", &start, "--frames", &frames, "--seed", &seed],
    )
}

/// `configs/synthetic.toml` with 1000 ORB features instead of 2000 (a second, fast extractor
/// for the experiment tests), written to `dir/orb1000.toml`.
fn orb_1000_config(dir: &Path) -> PathBuf {
    config_with(
        dir,
        "orb1000.toml",
        "n_features = 2000",
        "n_features = 1000",
    )
}

fn kitti_lines(path: &Path) -> usize {
    kitti_poses(path).len()
}

#[test]
fn run_evaluate_save_map_with_orb_and_the_default_model() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, gt) = render(&tmp.path().join("synth"), "00", 0, 0, FRAMES);
    // SuperPoint keeps ~300 keypoints above its threshold at 620×188 against ORB's 2000, fewer
    // than ORB-SLAM2's 500 stereo points to initialise: the learned model runs with 100.
    let learned_config = config_with(
        tmp.path(),
        "learned.toml",
        "min_init_points = 500",
        "min_init_points = 100",
    );
    let mut archs = vec![Some("orb")];
    if shared_weights().is_some() {
        archs.push(None); // the default model
    }
    let mut maps = Vec::new();
    for arch in archs {
        let name = arch.unwrap_or("default");
        let out = tmp.path().join(name);
        let map = out.join("map.sspmap");
        let cfg = if arch.is_some() {
            config()
        } else {
            learned_config.clone()
        };
        let mut args = vec![
            "run",
            s(&seq),
            "--config",
            s(&cfg),
            "--deterministic",
            "--out",
            s(&out),
            "--save-map",
            s(&map),
            "--json",
        ];
        if let Some(a) = arch {
            args.extend(["--arch", a]);
        }
        let stats = json(&ok(&args));
        // The printed JSON is stats.json.
        let file: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("stats.json")).unwrap())
                .unwrap();
        assert_eq!(stats, file);
        assert_eq!(stats["frames"], FRAMES);
        assert_eq!(stats["frames_lost"], 0, "{name}: {stats}");
        assert!(stats["keyframes"].as_u64().unwrap() >= 2, "{stats}");
        match arch {
            Some(a) => assert_eq!(stats["model"]["arch"], a),
            None => {
                let m = stats["model"]["arch"].as_str().unwrap();
                assert!(m == "sp-v1" || m == "ssp", "{stats}");
                assert!(stats["model"]["source"]
                    .as_str()
                    .unwrap()
                    .starts_with("default"));
            }
        }
        assert_eq!(kitti_lines(&out.join("trajectory.txt")), FRAMES);
        let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
        assert_eq!(csv.lines().count(), FRAMES + 1);
        assert!(csv.lines().nth(1).unwrap().contains(",Ok,"), "{csv}");
        let kf = std::fs::read_to_string(out.join("keyframes.txt")).unwrap();
        let n_kf = kf
            .lines()
            .filter(|l| !l.starts_with('#'))
            .inspect(|l| assert_eq!(l.split_whitespace().count(), 8, "{l}"))
            .count();
        assert_eq!(stats["keyframes"].as_u64().unwrap() as usize, n_kf);

        let ape = json(&ok(&[
            "eval",
            "ape",
            s(&gt),
            s(&out.join("trajectory.txt")),
            "--align",
            "se3",
            "--json",
        ]));
        let rmse = ape["rmse"].as_f64().unwrap();
        assert!(rmse < MAX_ATE_M, "{name}: ATE {rmse} m ≥ {MAX_ATE_M} m");
        let rpe = json(&ok(&[
            "eval",
            "rpe",
            s(&gt),
            s(&out.join("trajectory.txt")),
            "--json",
        ]));
        assert_eq!(rpe["n"], FRAMES - 1);

        let bytes = std::fs::read(&map).unwrap();
        assert_eq!(&bytes[..8], b"SSPMAP\0\0");
        maps.push((name.to_string(), map, stats));
    }

    // The map made with ORB cannot be loaded by a run with another extractor.
    let (_, orb_map, _) = &maps[0];
    if maps.len() > 1 {
        fails_with(
            &[
                "run",
                s(&seq),
                "--load-map",
                s(orb_map),
                "--out",
                s(&tmp.path().join("x")),
            ],
            &["map.sspmap", "made with extractor", "this run uses"],
        );
    }
    // A truncated map is a clear error naming the file.
    let bad = tmp.path().join("orb.sspmap");
    let bytes = std::fs::read(orb_map).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 3]).unwrap();
    fails_with(
        &[
            "run",
            s(&seq),
            "--arch",
            "orb",
            "--load-map",
            s(&bad),
            "--out",
            s(&tmp.path().join("y")),
        ],
        &["orb.sspmap", "checksum mismatch"],
    );
    // Reloading the map in localisation mode: the first frame is relocalised in the saved map
    // by bag of words, every frame is then tracked against it, no keyframe is added, and the
    // poses are in the saved map's world frame, i.e. the ground truth's (the saving run started
    // at the same first frame), so they match it without any alignment.
    let saved_keyframes = maps[0].2["keyframes"].as_u64().unwrap();
    let localised = tmp.path().join("localised");
    let stats = json(&ok(&[
        "run",
        s(&seq),
        "--config",
        s(&config()),
        "--arch",
        "orb",
        "--deterministic",
        "--load-map",
        s(orb_map),
        "--localization-only",
        "--out",
        s(&localised),
        "--json",
    ]));
    assert_eq!(stats["map_loaded"], s(orb_map));
    assert_eq!(stats["localization_only"], true);
    assert_eq!(stats["relocalisations"][0], 0, "{stats}");
    assert_eq!(stats["frames_lost"], 0, "{stats}");
    assert_eq!(
        stats["keyframes"].as_u64().unwrap(),
        saved_keyframes,
        "{stats}"
    );
    assert_eq!(kitti_lines(&localised.join("trajectory.txt")), FRAMES);
    let ape = json(&ok(&[
        "eval",
        "ape",
        s(&gt),
        s(&localised.join("trajectory.txt")),
        "--align",
        "none",
        "--json",
    ]));
    let rmse = ape["rmse"].as_f64().unwrap();
    assert!(
        rmse < MAX_ATE_M,
        "localisation: unaligned ATE {rmse} m ≥ {MAX_ATE_M} m"
    );

    // Reloading the map and continuing to map on the same sequence: the loaded keyframes are
    // kept and new ones may join them.
    let again = tmp.path().join("again");
    let stats = json(&ok(&[
        "run",
        s(&seq),
        "--config",
        s(&config()),
        "--arch",
        "orb",
        "--deterministic",
        "--load-map",
        s(orb_map),
        "--out",
        s(&again),
        "--json",
    ]));
    assert_eq!(stats["map_loaded"], s(orb_map));
    assert_eq!(stats["localization_only"], false);
    assert_eq!(stats["relocalisations"][0], 0, "{stats}");
    assert_eq!(kitti_lines(&again.join("trajectory.txt")), FRAMES);
    assert!(
        stats["keyframes"].as_u64().unwrap() >= saved_keyframes,
        "{stats}"
    );
}

#[test]
fn experiment_table_equals_eval_compare() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("synth");
    // From pose 8 of the tiny path: straight, then the turn (a straight path is degenerate for
    // the Sim3 alignment).
    let seqs = [render(&root, "00", 0, 8, 14), render(&root, "01", 1, 8, 14)];
    // The two extractors: ORB-SLAM2's 2000 ORB features and ORB with 1000 (fast on the CPU;
    // the learned models are exercised by the test above).
    let orb_1000 = orb_1000_config(tmp.path());
    let recipe = tmp.path().join("recipe.toml");
    std::fs::write(
        &recipe,
        format!(
            "name = \"tiny2x2\"\nruns = 3\njobs = 2\nseed = 10\nconfig = \"{}\"\nalign = \"sim3\"\n\
             [[sequence]]\nname = \"00\"\npath = \"synth/sequences/00\"\n\
             [[sequence]]\nname = \"01\"\npath = \"synth/sequences/01\"\ngt = \"synth/poses/01.txt\"\n\
             [[extractor]]\nname = \"orb\"\narch = \"orb\"\n\
             [[extractor]]\nname = \"orb-1000\"\narch = \"orb\"\nconfig = \"{}\"\n",
            s(&config()),
            s(&orb_1000)
        ),
    )
    .unwrap();
    let table = json(&ok(&["-q", "experiment", s(&recipe), "--json"]));
    let dir = tmp.path().join("recipe");
    for f in [
        "table2.md",
        "table2.csv",
        "table2.json",
        "plots/00_ape.png",
        "plots/01_rpe.png",
    ] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let on_disk: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("table2.json")).unwrap()).unwrap();
    assert_eq!(on_disk, table);
    for (i, (_, gt)) in seqs.iter().enumerate() {
        let name = format!("{i:02}");
        for metric in ["ape", "rpe"] {
            let groups: Vec<String> = ["orb", "orb-1000"]
                .iter()
                .map(|e| format!("{e}={}/runs/{name}/{e}/*/trajectory.txt", dir.display()))
                .collect();
            let c = json(&ok(&[
                "eval",
                "compare",
                "--gt",
                s(gt),
                "--group",
                &groups[0],
                "--group",
                &groups[1],
                "--metric",
                metric,
                "--align",
                "sim3",
                "--stat",
                "mean",
                "--json",
            ]));
            let t = &table["sequences"][&name][metric];
            for e in ["orb", "orb-1000"] {
                assert_eq!(t[e]["runs"].as_array().unwrap().len(), 3);
                for key in ["runs", "mean", "std", "p_value"] {
                    assert_eq!(t[e][key], c[e][key], "{name} {metric} {e} {key}");
                }
            }
            assert!(t["orb"]["p_value"].as_f64().is_some(), "{t}");
        }
    }
    // Each run has its own folder and seed.
    let stats: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("runs/01/orb-1000/2/stats.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(stats["seed"], 12);
    assert_eq!(stats["deterministic"], false);

    // Resumable: a second call keeps the finished runs (their files are untouched).
    let traj = dir.join("runs/00/orb/0/trajectory.txt");
    let before = std::fs::metadata(&traj).unwrap().modified().unwrap();
    let again = json(&ok(&["-q", "experiment", s(&recipe), "--json"]));
    assert_eq!(again, table);
    assert_eq!(
        std::fs::metadata(&traj).unwrap().modified().unwrap(),
        before
    );
    // `collect` builds the same table from the folder.
    assert_eq!(
        json(&ok(&["-q", "experiment", "collect", s(&dir), "--json"])),
        table
    );

    // Slurm: same layout, one command line per run.
    let slurm_out = tmp.path().join("slurm-exp");
    ok(&[
        "-q",
        "experiment",
        s(&recipe),
        "--emit",
        "slurm",
        "--slurm-partition",
        "gpu-short",
        "--slurm-account",
        "lab42",
        "--slurm-time",
        "02:00:00",
        "--slurm-module",
        "gcc/12",
        "--out",
        s(&slurm_out),
    ]);
    let jobs = std::fs::read_to_string(slurm_out.join("slurm/jobs.txt")).unwrap();
    assert_eq!(jobs.lines().count(), 2 * 2 * 3);
    assert!(jobs.contains(&format!(
        "--out {}",
        s(&slurm_out.join("runs/01/orb-1000/2"))
    )));
    let array = std::fs::read_to_string(slurm_out.join("slurm/array.sbatch")).unwrap();
    assert!(array.contains("#SBATCH --array=0-11%2"), "{array}");
    for line in [
        "#SBATCH --partition=gpu-short\n",
        "#SBATCH --account=lab42\n",
        "#SBATCH --time=02:00:00\n",
        "#SBATCH --cpus-per-task=2\n",
        "\nmodule load gcc/12\n",
    ] {
        assert!(array.contains(line), "{line:?} not in {array}");
    }
    let submit = std::fs::read_to_string(slurm_out.join("slurm/submit.sh")).unwrap();
    assert!(submit.contains("--dependency=afterany:"), "{submit}");
    // Before any task ran, collect names each cell and its missing runs.
    fails_with(
        &["experiment", "collect", s(&slurm_out)],
        &[
            "extractor 'orb-1000': 0 of 3 finished",
            "run 2 (not started)",
        ],
    );
    // A value that would break the script is refused.
    fails_with(
        &[
            "experiment",
            s(&recipe),
            "--emit",
            "slurm",
            "--slurm-partition",
            "a b",
            "--out",
            s(&slurm_out),
        ],
        &["--slurm-partition", "\"a b\""],
    );
}

/// A run that crashes is a result (issue #24): the experiment goes on, the table counts and
/// lists the crashed runs with their error (`table2.md`, `table2.json` `run_status`) instead of
/// dropping them, and a second `ssp experiment` does not run them again.
#[test]
fn crashed_runs_are_counted_in_the_table_not_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("synth");
    render(&root, "00", 0, 8, 14);
    // A config that `ssp run` refuses when the run starts: every run of that cell crashes.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[slam]\nfsp = 10.0\n").unwrap();
    let recipe = tmp.path().join("recipe.toml");
    std::fs::write(
        &recipe,
        format!(
            "runs = 2\ndeterministic = true\nconfig = \"{}\"\n\
             [[sequence]]\nname = \"00\"\npath = \"synth/sequences/00\"\n\
             [[extractor]]\nname = \"orb\"\narch = \"orb\"\n\
             [[extractor]]\nname = \"orb-bad\"\narch = \"orb\"\nconfig = \"{}\"\n",
            s(&config()),
            s(&bad)
        ),
    )
    .unwrap();
    let out = tmp.path().join("exp");
    let table = json(&ok(&[
        "-q",
        "experiment",
        s(&recipe),
        "--out",
        s(&out),
        "--json",
    ]));
    let status = &table["run_status"]["00"];
    assert_eq!(status["orb"]["finished"], 2, "{table}");
    assert_eq!(status["orb-bad"]["finished"], 0, "{table}");
    let crashed = status["orb-bad"]["crashed"].as_array().unwrap();
    assert_eq!(crashed.len(), 2);
    assert!(
        crashed[0]["error"].as_str().unwrap().contains("fsp"),
        "{table}"
    );
    // The finished cell is averaged over its runs; the crashed one has no mean.
    assert_eq!(
        table["sequences"]["00"]["ape"]["orb"]["runs"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    assert!(
        table["sequences"]["00"]["ape"].get("orb-bad").is_none(),
        "{table}"
    );
    let md = std::fs::read_to_string(out.join("table2.md")).unwrap();
    assert!(
        md.contains("– (every run crashed)")
            && md.contains("00 / orb-bad: 0 of 2 runs finished")
            && md.contains("run 1 crashed: "),
        "{md}"
    );
    // Started again, the crashed runs are results, not work left: nothing runs again.
    let stamp = |r: usize| {
        std::fs::metadata(out.join(format!("runs/00/orb-bad/{r}/failed.json")))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before = stamp(0);
    ok(&["-q", "experiment", s(&recipe), "--out", s(&out)]);
    assert_eq!(stamp(0), before);
}

/// An experiment killed with SIGKILL in the middle and started again keeps its finished runs
/// (their `stats.json` untouched), redoes the interrupted one and ends with the table of an
/// uninterrupted experiment (issue #24; deterministic runs, so the tables are equal).
#[test]
fn an_experiment_killed_mid_way_resumes_to_the_same_table() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("synth");
    render(&root, "00", 0, 8, 14);
    let orb_1000 = orb_1000_config(tmp.path());
    let recipe = tmp.path().join("recipe.toml");
    std::fs::write(
        &recipe,
        format!(
            "name = \"kill\"\nruns = 3\ndeterministic = true\nconfig = \"{}\"\n\
             [[sequence]]\nname = \"00\"\npath = \"synth/sequences/00\"\n\
             [[extractor]]\nname = \"orb\"\narch = \"orb\"\n\
             [[extractor]]\nname = \"orb-1000\"\narch = \"orb\"\nconfig = \"{}\"\n",
            s(&config()),
            s(&orb_1000)
        ),
    )
    .unwrap();
    let whole = tmp.path().join("whole");
    ok(&["-q", "experiment", s(&recipe), "--out", s(&whole)]);

    let killed = tmp.path().join("killed");
    let finished = |dir: &Path| -> Vec<PathBuf> {
        let mut v = Vec::new();
        for ex in ["orb", "orb-1000"] {
            for r in 0..3 {
                let p = dir.join(format!("runs/00/{ex}/{r}/stats.json"));
                if p.is_file() {
                    v.push(p);
                }
            }
        }
        v
    };
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ssp"))
        .args(["-q", "experiment", s(&recipe), "--out", s(&killed)])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once two of the six runs are finished (each takes about a second).
    let started = std::time::Instant::now();
    while finished(&killed).len() < 2 {
        assert!(
            started.elapsed().as_secs() < 300,
            "no runs finished in 300 s"
        );
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let kept = finished(&killed);
    assert!(
        !kept.is_empty() && kept.len() < 6,
        "{} finished",
        kept.len()
    );
    let stamps: Vec<_> = kept
        .iter()
        .map(|p| std::fs::metadata(p).unwrap().modified().unwrap())
        .collect();
    // Before it is resumed, collect says which runs are missing.
    fails_with(
        &["experiment", "collect", s(&killed)],
        &["of 3 finished", "missing run"],
    );
    ok(&["-q", "experiment", s(&recipe), "--out", s(&killed)]);
    assert_eq!(finished(&killed).len(), 6);
    for (p, t) in kept.iter().zip(&stamps) {
        assert_eq!(
            std::fs::metadata(p).unwrap().modified().unwrap(),
            *t,
            "{} was rewritten",
            p.display()
        );
    }
    let table = |dir: &Path| -> Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("table2.json")).unwrap()).unwrap()
    };
    assert_eq!(table(&killed), table(&whole));
}

/// Crash-safe map files (issue #22): `ssp run --save-map FILE` killed with SIGKILL at points
/// spread over the run (fixed seed; the save itself is at the end) leaves the previous map
/// file whole and loadable every time, and a bit flipped in a map file is refused by its
/// checksum.
#[test]
fn a_run_killed_while_saving_its_map_leaves_the_previous_map_loadable() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, _) = render(&tmp.path().join("synth"), "00", 0, 0, 20);
    let map = tmp.path().join("map.sspmap");
    let args = |out: &Path| -> Vec<String> {
        [
            "-q",
            "run",
            s(&seq),
            "--config",
            s(&config()),
            "--arch",
            "orb",
            "--deterministic",
            "--no-loop-closing",
            "--save-map",
            s(&map),
            "--out",
            s(out),
        ]
        .iter()
        .map(|a| a.to_string())
        .collect()
    };
    let started = std::time::Instant::now();
    let first: Vec<String> = args(&tmp.path().join("first"));
    ok(&first.iter().map(String::as_str).collect::<Vec<_>>());
    let full_ms = started.elapsed().as_millis() as u64;
    let (_, reference) = ssp_slam::map_io::load(&map).unwrap();
    let keyframes = reference.num_keyframes();
    assert!(keyframes > 2, "{keyframes} keyframes");
    // Kill points spread over 40–110 % of a whole run (an LCG with a fixed seed).
    let mut state: u64 = 22;
    for k in 0..6 {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let at = full_ms * (40 + (state >> 33) % 71) / 100;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ssp"))
            .args(args(&tmp.path().join(format!("killed-{k}"))))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(at));
        let _ = child.kill();
        child.wait().unwrap();
        let (_, m) = ssp_slam::map_io::load(&map)
            .unwrap_or_else(|e| panic!("kill {k} at {at} ms: the map does not load: {e}"));
        // Deterministic runs make the same map: old or new, it is a whole one.
        assert_eq!(m.num_keyframes(), keyframes, "kill {k} at {at} ms");
    }
    // One bit flipped in the middle: refused, naming the file and the checksum.
    let mut bytes = std::fs::read(&map).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x10;
    let flipped = tmp.path().join("flipped.sspmap");
    std::fs::write(&flipped, &bytes).unwrap();
    let e = ssp_slam::map_io::load(&flipped).unwrap_err().to_string();
    assert!(
        e.contains("flipped.sspmap") && e.contains("checksum"),
        "{e}"
    );
}

#[cfg(not(feature = "rerun"))]
#[test]
fn recording_without_the_feature_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let (seq, _) = render(&tmp.path().join("synth"), "00", 0, 0, 2);
    fails_with(
        &[
            "run",
            s(&seq),
            "--arch",
            "orb",
            "--rerun",
            s(&tmp.path().join("r.rrd")),
            "--out",
            s(&tmp.path().join("o")),
        ],
        &["without the `rerun` feature", "--features rerun"],
    );
}
