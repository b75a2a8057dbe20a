//! `ssp demo`: the README's first command. Runs the parts of the system that exist, end to end,
//! on the embedded default inputs, writing everything to `demo-out/`:
//!
//! 1. renders a small synthetic KITTI-format stereo sequence with ground truth (reused if a
//!    complete one is already there),
//! 2. describes it (`ssp info`),
//! 3. extracts features on its first frame with ORB and, where the shared pretrained weights are
//!    present, SuperPoint (`sp-v1`), drawing the keypoints,
//! 4. runs stereo SLAM with ORB on it and evaluates the trajectory (APE, SE3 alignment, plot),
//! 5. reproduces the Semantic SuperPoint paper's Table II comparison (ORB vs Sp vs SSp, APE after
//!    Sim3 alignment, Kruskal–Wallis p) from its published runs when the shared data has them.
//!
//! Not yet: SLAM with the project's own trained model (none is shipped yet), loop closing and
//! the Rerun recording; the demo says so instead of pretending.

use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// Arguments of `ssp demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// The shared data folder (KITTI poses, paper runs, pretrained weights).
    #[arg(long, default_value = "../shared/data")]
    pub shared: PathBuf,
    /// Synthetic preset to render.
    #[arg(long, default_value = "tiny")]
    pub preset: String,
}

fn step(title: &str) {
    println!("\n=== {title}");
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Runs the demo; `dispatch` runs one `ssp` command line.
pub fn run(args: DemoArgs, dispatch: &dyn Fn(&[String]) -> Result<()>) -> Result<()> {
    let started = std::time::Instant::now();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let synth_root = args.out.join("synth");
    let seq = synth_root.join("sequences").join("00");
    let cmd = |parts: &[&str]| -> Vec<String> {
        std::iter::once("ssp")
            .chain(parts.iter().copied())
            .map(String::from)
            .collect()
    };

    step("1. synthetic stereo sequence with ground truth");
    if ssp_datasets::kitti::KittiSequence::open(&seq, None).is_ok() {
        println!("reusing the complete sequence in {}", seq.display());
    } else {
        if synth_root.exists() {
            std::fs::remove_dir_all(&synth_root)
                .with_context(|| format!("cannot clear {}", synth_root.display()))?;
        }
        dispatch(&cmd(&[
            "synth",
            "--preset",
            &args.preset,
            "--out",
            &s(&synth_root),
            "--seq",
            "00",
        ]))?;
    }

    step("2. what the sequence holds");
    dispatch(&cmd(&["info", &s(&seq)]))?;

    step("3. features on the first left frame");
    let frame = seq.join("image_0").join("000000.png");
    let orb_png = args.out.join("keypoints_orb.png");
    dispatch(&cmd(&[
        "extract",
        "--arch",
        "orb",
        &s(&frame),
        "--draw",
        &s(&orb_png),
    ]))?;
    println!("ORB keypoints drawn to {}", orb_png.display());
    let sp_weights = args.shared.join("weights/superpoint_v1/superpoint.gguf");
    if sp_weights.is_file() {
        let sp_png = args.out.join("keypoints_sp-v1.png");
        dispatch(&cmd(&[
            "extract",
            "--arch",
            "sp-v1",
            "--weights",
            &s(&sp_weights),
            &s(&frame),
            "--top-k",
            "1000",
            "--draw",
            &s(&sp_png),
        ]))?;
        println!(
            "SuperPoint (Magic Leap's pretrained weights, non-commercial licence) keypoints drawn to {}",
            sp_png.display()
        );
    } else {
        println!(
            "(pretrained SuperPoint weights not found at {}: skipped)",
            sp_weights.display()
        );
    }

    step("4. stereo SLAM (ORB, deterministic) on the sequence, evaluated against ground truth");
    let run_dir = args.out.join("run");
    dispatch(&cmd(&[
        "run",
        &s(&seq),
        "--arch",
        "orb",
        "--deterministic",
        "--out",
        &s(&run_dir),
    ]))?;
    let gt_poses = synth_root.join("poses").join("00.txt");
    let ape_png = args.out.join("ape.png");
    dispatch(&cmd(&[
        "eval",
        "ape",
        &s(&gt_poses),
        &s(&run_dir.join("trajectory.txt")),
        "--align",
        "se3",
        "--plot",
        &s(&ape_png),
    ]))?;
    println!(
        "trajectory, keyframes and stats in {}; trajectory plot {}",
        run_dir.display(),
        ape_png.display()
    );

    step("5. the paper's Table II from its published runs (KITTI 00, monocular, APE after Sim3)");
    let runs = args.shared.join("ssp_paper_runs/00");
    let gt = args.shared.join("kitti/poses/00.txt");
    let times = args.shared.join("kitti/poses/00_times.txt");
    if runs.is_dir() && gt.is_file() && times.is_file() {
        let plot = args.out.join("table2_kitti00.png");
        let groups: Vec<String> = ["orb", "sp", "ssp"]
            .iter()
            .map(|g| format!("{g}={}", runs.join(g).join("*.txt").display()))
            .collect();
        let mut c = cmd(&["eval", "compare", "--gt", &s(&gt), "--gt-times", &s(&times)]);
        for g in &groups {
            c.push("--group".into());
            c.push(g.clone());
        }
        c.extend(
            [
                "--metric",
                "ape",
                "--align",
                "sim3",
                "--stat",
                "mean",
                "--plot",
                &s(&plot),
            ]
            .iter()
            .map(|x| x.to_string()),
        );
        dispatch(&c)?;
        println!("box plot written to {}", plot.display());
    } else {
        println!(
            "(paper runs not found under {}: skipped)",
            args.shared.display()
        );
    }

    step("done");
    println!(
        "outputs in {} ({:.1} s). Not yet in the demo: SLAM with our own trained model, loop \
         closing, the Rerun recording; `ssp --help` lists what is there today.",
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
