//! End-to-end tests of `ssp eval` on the shared real data: the CLI contract of issue 3 (flags,
//! JSON keys), agreement with evo / scipy, and clear errors on bad input.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn data() -> Option<PathBuf> {
    ssp_testdata::shared("")
}

fn ssp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ssp"))
        .args(args)
        .output()
        .unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn json_ok(args: &[&str]) -> Value {
    let out = ssp(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn close(v: &Value, key: &str, want: f64) {
    let got = v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("missing {key} in {v}"));
    assert!(
        (got - want).abs() <= 1e-6 * want.abs().max(1e-9),
        "{key}: {got} vs {want}"
    );
}

fn keys(v: &Value) -> Vec<String> {
    let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
    k.sort();
    k
}

/// `ssp eval compare --gt GT [--gt-times TIMES] --group G... EXTRA...` as arguments.
fn compare_args(gt: &Path, times: Option<&Path>, groups: &[String], extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = vec!["eval".into(), "compare".into(), "--gt".into(), s(gt).into()];
    if let Some(t) = times {
        a.extend(["--gt-times".into(), s(t).into()]);
    }
    for g in groups {
        a.extend(["--group".into(), g.clone()]);
    }
    a.extend(extra.iter().map(|x| x.to_string()));
    a
}

/// The paper's groups of one sequence: `NAME=DATA/ssp_paper_runs/SEQ/NAME/*.txt`.
fn paper_groups(d: &Path, seq: &str, names: &[&str]) -> Vec<String> {
    names
        .iter()
        .map(|g| format!("{g}={}/ssp_paper_runs/{seq}/{g}/*.txt", d.display()))
        .collect()
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// Fails with a non-zero exit, nothing on stdout, and a message containing `needle`.
fn fails_with(args: &[&str], needle: &str) {
    let out = ssp(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} should fail");
    assert!(
        out.stdout.is_empty(),
        "{args:?} printed {:?}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(err.contains(needle), "{args:?}: '{needle}' not in: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn ape_json_matches_evo_reference() {
    let Some(d) = data() else { return };
    let (gt, est) = (
        d.join("evo/KITTI_00_gt.txt"),
        d.join("evo/KITTI_00_ORB.txt"),
    );
    // evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -as (REFERENCE.md; full precision from
    // evo's --save_results stats.json)
    let v = json_ok(&["eval", "ape", s(&gt), s(&est), "--align", "sim3", "--json"]);
    assert_eq!(
        keys(&v),
        ["max", "mean", "median", "min", "n", "rmse", "scale", "sse", "std"]
    );
    close(&v, "rmse", 0.937709073611404);
    close(&v, "mean", 0.8726926319693136);
    close(&v, "median", 0.8446910134863976);
    close(&v, "std", 0.3430829008266512);
    close(&v, "min", 0.17951466687995615);
    close(&v, "max", 2.693499863613383);
    close(&v, "sse", 3992.8936108752687);
    close(&v, "scale", 1.0046980764526638);
    assert_eq!(v["n"], 4541);
    // evo_ape tum freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam.txt -a (timestamp association)
    let v = json_ok(&[
        "eval",
        "ape",
        s(&d.join("evo/freiburg1_xyz-groundtruth.txt")),
        s(&d.join("evo/freiburg1_xyz-rgbdslam.txt")),
        "--align",
        "se3",
        "--json",
    ]);
    close(&v, "rmse", 0.013470088849733695);
    assert_eq!(v["n"], 785);
    close(&v, "scale", 1.0);
}

#[test]
fn rpe_json_matches_evo_reference() {
    let Some(d) = data() else { return };
    let (gt, est) = (
        d.join("evo/KITTI_00_gt.txt"),
        d.join("evo/KITTI_00_ORB.txt"),
    );
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt --delta 1 --delta_unit f -r angle_deg
    let v = json_ok(&[
        "eval",
        "rpe",
        s(&gt),
        s(&est),
        "--delta",
        "1",
        "--unit",
        "frames",
        "--relation",
        "angle_deg",
        "--json",
    ]);
    close(&v, "rmse", 0.11497352125979227);
    close(&v, "max", 2.196615406942412);
    assert_eq!(v["n"], 4540);
    // evo_rpe kitti KITTI_00_gt.txt KITTI_00_SPTAM.txt --delta 100 --delta_unit m --all_pairs
    let v = json_ok(&[
        "eval",
        "rpe",
        s(&gt),
        s(&d.join("evo/KITTI_00_SPTAM.txt")),
        "--delta",
        "100",
        "--unit",
        "meters",
        "--all-pairs",
        "--json",
    ]);
    close(&v, "rmse", 2.714585998251639);
    assert_eq!(v["n"], 4457);
}

#[test]
fn kitti_json() {
    let Some(d) = data() else { return };
    let v = json_ok(&[
        "eval",
        "kitti",
        s(&d.join("evo/KITTI_00_gt.txt")),
        s(&d.join("evo/KITTI_00_ORB.txt")),
        "--json",
    ]);
    assert_eq!(keys(&v), ["r_rel", "t_rel"]);
    // Independent numpy transcription of the KITTI devkit (see crates/eval/tests/kitti_devkit.rs).
    close(&v, "t_rel", 0.699728663858329);
    close(&v, "r_rel", 0.2533302348329912);
}

/// The Semantic SuperPoint paper's runs: reference values from evo 1.38.1 + scipy 1.17.1
/// (GT sampled at each keyframe's `times.txt` frame, `PosePath3D.align(correct_scale=True)`,
/// `APE(translation_part)` mean per run; `np.mean`/`np.std` across runs;
/// `scipy.stats.kruskal(sp_runs, ssp_runs)`).
#[test]
fn compare_reproduces_paper_runs() {
    let Some(d) = data() else { return };
    for (seq, sp, ssp_, p) in [
        (
            "00",
            (6.767073705738154, 1.1126716710481095),
            (6.651131376609934, 0.6149598711653284),
            0.7053513720635086,
        ),
        (
            "06",
            (11.95283363282575, 0.9398350393038337),
            (11.832666487725799, 0.41562551755296845),
            0.40567889528505463,
        ),
    ] {
        let args = compare_args(
            &d.join(format!("kitti/poses/{seq}.txt")),
            Some(&d.join(format!("kitti/poses/{seq}_times.txt"))),
            &paper_groups(&d, seq, &["sp", "ssp"]),
            &[
                "--metric", "ape", "--align", "sim3", "--stat", "mean", "--json",
            ],
        );
        let v = json_ok(&strs(&args));
        assert_eq!(keys(&v), ["sp", "ssp"]);
        for (name, (mean, std)) in [("sp", sp), ("ssp", ssp_)] {
            let g = &v[name];
            assert_eq!(g["runs"].as_array().unwrap().len(), 10, "{seq} {name}");
            close(g, "mean", mean);
            close(g, "std", std);
            close(g, "p_value", p);
        }
    }
}

/// The paper's Table II rows from its published runs through `ssp experiment collect`, the
/// code path of our own experiments (issue #24): the runs laid out as an experiment folder
/// (`runs/SEQ/EXTRACTOR/R/keyframes.txt`, a recipe with `trajectory = "keyframes"`) give the
/// same means, stds and p-values as `ssp eval compare` (and evo + scipy, see above).
#[test]
fn experiment_collect_reproduces_the_papers_table_ii() {
    let Some(d) = data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let exp = dir.path().join("paper");
    let mut recipe =
        String::from("name = \"paper\"\nruns = 10\nmode = \"mono\"\ntrajectory = \"keyframes\"\n");
    for seq in ["00", "06"] {
        // The sequence folder only needs its times.txt for the keyframe association.
        let seq_dir = dir.path().join(format!("kitti/sequences/{seq}"));
        std::fs::create_dir_all(&seq_dir).unwrap();
        std::fs::copy(
            d.join(format!("kitti/poses/{seq}_times.txt")),
            seq_dir.join("times.txt"),
        )
        .unwrap();
        recipe.push_str(&format!(
            "[[sequence]]\nname = \"{seq}\"\npath = \"{}\"\ngt = \"{}\"\n",
            seq_dir.display(),
            d.join(format!("kitti/poses/{seq}.txt")).display()
        ));
        for ex in ["orb", "sp", "ssp"] {
            for r in 0..10 {
                let run = exp.join(format!("runs/{seq}/{ex}/{r}"));
                std::fs::create_dir_all(&run).unwrap();
                std::fs::copy(
                    d.join(format!("ssp_paper_runs/{seq}/{ex}/{r}.txt")),
                    run.join("keyframes.txt"),
                )
                .unwrap();
                std::fs::write(run.join("stats.json"), "{}").unwrap();
            }
        }
    }
    for ex in ["orb", "sp", "ssp"] {
        recipe.push_str(&format!(
            "[[extractor]]\nname = \"{ex}\"\narch = \"{ex}\"\n"
        ));
    }
    std::fs::write(exp.join("recipe.toml"), recipe).unwrap();
    let v = json_ok(&[
        "-q",
        "experiment",
        "collect",
        exp.to_str().unwrap(),
        "--json",
    ]);
    // ssp eval compare's figures (compare_reproduces_paper_runs; ORB and the three-group p
    // from `ssp eval compare` with the three groups, docs/RESULTS.md).
    let ape00 = &v["sequences"]["00"]["ape"];
    close(&ape00["sp"], "mean", 6.767073705738154);
    close(&ape00["sp"], "std", 1.1126716710481095);
    close(&ape00["ssp"], "mean", 6.651131376609934);
    close(&ape00["ssp"], "std", 0.6149598711653284);
    let orb = ape00["orb"]["mean"].as_f64().unwrap();
    assert!((orb - 5.539).abs() < 5e-4, "{orb}");
    let p = ape00["sp"]["p_value"].as_f64().unwrap();
    assert!((p - 2.76e-3).abs() < 5e-5, "{p}");
    let ape06 = &v["sequences"]["06"]["ape"];
    close(&ape06["sp"], "mean", 11.95283363282575);
    close(&ape06["ssp"], "mean", 11.832666487725799);
    let orb = ape06["orb"]["mean"].as_f64().unwrap();
    assert!((orb - 13.327).abs() < 5e-4, "{orb}");
    assert_eq!(ape06["orb"]["runs"].as_array().unwrap().len(), 10);
    assert!(exp.join("table2.md").is_file() && exp.join("plots/00_ape.png").is_file());
}

#[test]
fn compare_three_groups_and_box_plot() {
    let Some(d) = data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("box.png");
    let groups = paper_groups(&d, "00", &["orb", "sp", "ssp"]);
    let (gt, times) = (
        d.join("kitti/poses/00.txt"),
        d.join("kitti/poses/00_times.txt"),
    );
    let v = json_ok(&strs(&compare_args(
        &gt,
        Some(&times),
        &groups,
        &["--json", "--plot", s(&png)],
    )));
    // scipy.stats.kruskal(orb, sp, ssp) on the per-run means (see above): p = 0.002755339789989292.
    close(&v["orb"], "p_value", 0.002755339789989292);
    close(&v["orb"], "mean", 5.538573944555886);
    close(&v["orb"], "std", 0.54610204714606);
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    // Plain-text table.
    let out = ssp(&strs(&compare_args(&gt, Some(&times), &groups[..1], &[])));
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("orb") && text.contains("5.538574"), "{text}");
}

#[test]
fn ape_plot_and_keyframe_mode() {
    let Some(d) = data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("ape.png");
    let svg = dir.path().join("ape.svg");
    let v = json_ok(&[
        "eval",
        "ape",
        s(&d.join("kitti/poses/00.txt")),
        s(&d.join("ssp_paper_runs/00/sp/0.txt")),
        "--gt-times",
        s(&d.join("kitti/poses/00_times.txt")),
        "--align",
        "sim3",
        "--json",
        "--plot",
        s(&png),
        "--plot",
        s(&svg),
    ]);
    // First Sp run of KITTI 00 (evo, as in compare_reproduces_paper_runs): mean 8.851503236290347.
    close(&v, "mean", 8.851503236290347);
    assert_eq!(v["n"], 2546);
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    assert!(std::fs::read_to_string(&svg).unwrap().starts_with("<svg"));
}

#[test]
fn bad_inputs_are_clear_errors() {
    let Some(d) = data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let w = |name: &str, text: String| -> PathBuf {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let gt = d.join("evo/KITTI_00_gt.txt");
    let orb = std::fs::read_to_string(d.join("evo/KITTI_00_ORB.txt")).unwrap();
    let short = w(
        "short.txt",
        orb.lines().take(100).map(|l| format!("{l}\n")).collect(),
    );
    fails_with(
        &["eval", "ape", s(&gt), s(&short)],
        "must have the same length",
    );
    fails_with(&["eval", "kitti", s(&gt), s(&short)], "same length");

    // No overlapping timestamps: the estimate shifted by 1000 s.
    let est = std::fs::read_to_string(d.join("evo/freiburg1_xyz-rgbdslam.txt")).unwrap();
    let shifted: String = est
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let mut f: Vec<String> = l.split_whitespace().map(String::from).collect();
            f[0] = format!("{:.6}", f[0].parse::<f64>().unwrap() + 1000.0);
            f.join(" ") + "\n"
        })
        .collect();
    let shifted = w("shifted.txt", shifted);
    let fr1 = d.join("evo/freiburg1_xyz-groundtruth.txt");
    fails_with(
        &["eval", "ape", s(&fr1), s(&shifted)],
        "no matching timestamps",
    );
    // ... and the offset brings them back (evo --t_offset).
    let v = json_ok(&[
        "eval",
        "ape",
        s(&fr1),
        s(&shifted),
        "--t-offset",
        "-1000",
        "--json",
    ]);
    assert_eq!(v["n"], 785);

    let two: String = orb.lines().take(2).map(|l| format!("{l}\n")).collect();
    let two = w("two.txt", two);
    fails_with(
        &["eval", "ape", s(&two), s(&two), "--align", "sim3"],
        "need at least 3, got 2",
    );
    let same = w("same.txt", "1 0 0 5 0 1 0 5 0 0 1 5\n".repeat(5));
    fails_with(
        &["eval", "ape", s(&same), s(&same), "--align", "se3"],
        "degenerate",
    );
    fails_with(
        &["eval", "ape", s(&same), s(&same), "--align", "scale"],
        "degenerate",
    );
    let nan = w(
        "nan.txt",
        format!(
            "{}1 0 0 nan 0 1 0 0 0 0 1 0\n",
            orb.lines()
                .take(3)
                .map(|l| format!("{l}\n"))
                .collect::<String>()
        ),
    );
    fails_with(
        &["eval", "ape", s(&nan), s(&nan)],
        "nan.txt:4: column 4: non-finite value 'nan'",
    );
    fails_with(
        &[
            "eval",
            "ape",
            s(&gt),
            s(&d.join("ssp_paper_runs/00/sp/0.txt")),
        ],
        "--gt-times",
    );
    fails_with(
        &["eval", "rpe", s(&gt), s(&gt), "--delta", "100000"],
        "no pose pairs",
    );
    fails_with(
        &[
            "eval",
            "compare",
            "--gt",
            s(&gt),
            "--group",
            "a=/nonexistent/*.txt",
        ],
        "matches no files",
    );
    fails_with(
        &["eval", "ape", s(&gt), s(&gt), "--align", "affine"],
        "unknown alignment",
    );
}

/// Output piped into a reader that has gone (`ssp eval ape ... | head -1`) ends the process by
/// SIGPIPE, as for the Unix tools, not by a panic ("failed printing to stdout", exit 101).
#[test]
fn a_closed_output_pipe_ends_the_process_quietly() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::Stdio;
    let Some(d) = data() else { return };
    let (gt, est) = (
        d.join("evo/KITTI_00_gt.txt"),
        d.join("evo/KITTI_00_ORB.txt"),
    );
    let mut child = Command::new(env!("CARGO_BIN_EXE_ssp"))
        .args(["eval", "ape", s(&gt), s(&est), "--align", "sim3"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The reader leaves before the first line is written (the trajectories are read first).
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        out.status.signal(),
        Some(libc::SIGPIPE),
        "{:?}: {stderr}",
        out.status
    );
}
