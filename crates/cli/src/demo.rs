//! `ssp demo`: the README's first command. Runs the system end to end on embedded defaults,
//! writing everything to `demo-out/`:
//!
//! 1. renders a synthetic KITTI-format stereo sequence **with a loop** (the `loop` preset, 300
//!    frames taken every second pose of its 600, at half KITTI resolution 620×188; reused if a
//!    complete one is already there),
//! 2. describes it (`ssp info`) and draws ORB and SuperPoint keypoints on its first frame,
//! 3. runs stereo SLAM with the project's default model ([`crate::run::default_model`]: the
//!    shipped `ssp` model, or `sp-v1` with the shared weights while none is shipped) into
//!    `demo-out/`: `trajectory.txt`, `keyframes.txt`, `frames.csv`, `stats.json`, the saved map
//!    `map.sspmap` and, when built with the `rerun` feature, the recording `run.rrd`,
//! 4. evaluates it against the ground truth: APE and RPE (SE3 alignment; `ape_rpe.json`) and a
//!    PNG of the trajectories (`trajectory.png`),
//! 5. reproduces the Semantic SuperPoint paper's Table II comparison (ORB vs Sp vs SSp, APE after
//!    Sim3 alignment, Kruskal–Wallis p) from its published runs when the shared data has them,
//! 6. prints a summary (frames, keyframes, loops closed, ATE, fps; also `summary.json`) and how
//!    to open the recording.
//!
//! Loop closures are counted from `stats.json`'s `loops` key when the SLAM system reports one
//! (the summary says "not reported" otherwise).

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;
use ssp_eval::input::{load_pair, LoadOptions};
use ssp_eval::metrics::{Relation, RpeOptions};
use ssp_eval::{ape, rpe, AlignmentKind};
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
    /// Synthetic preset to render (it should contain a loop).
    #[arg(long, default_value = "loop")]
    pub preset: String,
    /// Frames to render.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Take every S-th pose of the preset's path.
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    /// Image width (intrinsics scale with it).
    #[arg(long, default_value_t = 620)]
    pub width: u32,
    /// Image height.
    #[arg(long, default_value_t = 188)]
    pub height: u32,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The demo's run settings (`demo-out/demo.toml`): `configs/synthetic.toml` except the
/// initialisation threshold. SuperPoint keeps ~300 keypoints above its detection threshold at
/// 620×188 where ORB keeps its 2000, fewer than ORB-SLAM2's 500 stereo points to initialise,
/// so the demo initialises from 100.
const DEMO_CONFIG: &str =
    "# Written by `ssp demo`: configs/synthetic.toml with min_init_points 100 (see demo.rs).
[slam]
fps = 10.0
th_depth = 35.0
min_init_points = 100

[orb]
n_features = 2000
scale_factor = 1.2
n_levels = 8
";

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Runs the demo; `dispatch` runs one `ssp` command line.
pub fn run(args: DemoArgs, quiet: bool, dispatch: &dyn Fn(&[String]) -> Result<()>) -> Result<()> {
    let started = std::time::Instant::now();
    let say = |text: &str| {
        if !quiet && !args.json {
            println!("{text}");
        }
    };
    let step = |title: &str| say(&format!("\n=== {title}"));
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let synth_root = args.out.join("synth");
    let seq = synth_root.join("sequences").join("00");
    // Sub-commands print their own results unless the demo is quiet or prints JSON.
    let sub_quiet = quiet || args.json;
    let cmd = |parts: &[&str]| -> Vec<String> {
        let mut v = vec!["ssp".to_string()];
        if sub_quiet {
            v.push("-q".into());
        }
        v.extend(parts.iter().map(|p| p.to_string()));
        v
    };

    step("1. synthetic stereo sequence with a loop, with ground truth");
    if ssp_datasets::kitti::KittiSequence::open(&seq, None).is_ok() {
        say(&format!(
            "reusing the complete sequence in {}",
            seq.display()
        ));
    } else {
        if synth_root.exists() {
            std::fs::remove_dir_all(&synth_root)
                .with_context(|| format!("cannot clear {}", synth_root.display()))?;
        }
        dispatch(&cmd(&[
            "synth",
            "--preset",
            &args.preset,
            "--frames",
            &args.frames.to_string(),
            "--stride",
            &args.stride.to_string(),
            "--width",
            &args.width.to_string(),
            "--height",
            &args.height.to_string(),
            "--out",
            &s(&synth_root),
            "--seq",
            "00",
        ]))?;
    }
    let t_synth = started.elapsed().as_secs_f64();

    step("2. what the sequence holds, and keypoints on its first left frame");
    dispatch(&cmd(&["info", &s(&seq)]))?;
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
    say(&format!("ORB keypoints drawn to {}", orb_png.display()));
    let model = crate::run::default_model(None, None)?;
    let model_arch = crate::run::arch_str(model.arch);
    if let Some(w) = model.weights.as_ref().filter(|w| w.is_file()) {
        let png = args.out.join(format!("keypoints_{model_arch}.png"));
        // The threshold the SLAM run uses: a trained model's own (its extractor.toml).
        let threshold = crate::run::ModelExtractorSettings::for_model(&model)?
            .detection_threshold
            .unwrap_or(ssp_features::postprocess::DEFAULT_THRESHOLD)
            .to_string();
        dispatch(&cmd(&[
            "extract",
            "--arch",
            model_arch,
            "--weights",
            &s(w),
            &s(&frame),
            "--top-k",
            "1000",
            "--threshold",
            &threshold,
            "--draw",
            &s(&png),
        ]))?;
        say(&format!(
            "{model_arch} keypoints drawn to {}",
            png.display()
        ));
    }

    step(&format!(
        "3. stereo SLAM with the default model ({model_arch}: {})",
        model.source
    ));
    let recording = args.out.join("run.rrd");
    let map_file = args.out.join("map.sspmap");
    let config = args.out.join("demo.toml");
    std::fs::write(&config, DEMO_CONFIG)
        .with_context(|| format!("cannot write {}", config.display()))?;
    let mut run = vec![
        "run".to_string(),
        s(&seq),
        "--out".into(),
        s(&args.out),
        "--config".into(),
        s(&config),
    ];
    run.extend(["--save-map".into(), s(&map_file)]);
    let rerun_built = cfg!(feature = "rerun");
    if rerun_built {
        run.extend(["--rerun".into(), s(&recording)]);
    }
    let run_refs: Vec<&str> = run.iter().map(String::as_str).collect();
    let t_run0 = std::time::Instant::now();
    dispatch(&cmd(&run_refs))?;
    let t_run = t_run0.elapsed().as_secs_f64();

    step("4. APE and RPE against the ground truth (SE3 alignment)");
    let gt_poses = synth_root.join("poses").join("00.txt");
    let traj = args.out.join("trajectory.txt");
    let plot = args.out.join("trajectory.png");
    dispatch(&cmd(&[
        "eval",
        "ape",
        &s(&gt_poses),
        &s(&traj),
        "--align",
        "se3",
        "--plot",
        &s(&plot),
    ]))?;
    let paired = load_pair(&gt_poses, &traj, &LoadOptions::default())
        .with_context(|| format!("pairing {} with {}", traj.display(), gt_poses.display()))?;
    let ate = ape(
        &paired.reference,
        &paired.estimate,
        AlignmentKind::Se3,
        Relation::Trans,
    )?;
    let rpe_t = rpe(
        &paired.reference,
        &paired.estimate,
        &RpeOptions {
            align: AlignmentKind::Se3,
            ..RpeOptions::default()
        },
    )?;
    let path_length: f64 = paired
        .reference
        .windows(2)
        .map(|w| (w[1].translation - w[0].translation).norm())
        .sum();
    let ape_rpe = json!({
        "ape": {"rmse": ate.stats.rmse, "mean": ate.stats.mean, "max": ate.stats.max,
                "n": ate.stats.n, "align": "se3"},
        "rpe": {"rmse": rpe_t.stats.rmse, "mean": rpe_t.stats.mean, "n": rpe_t.stats.n,
                "delta_frames": 1, "align": "se3"},
        "path_length_m": path_length,
    });
    std::fs::write(
        args.out.join("ape_rpe.json"),
        serde_json::to_string_pretty(&ape_rpe)? + "\n",
    )?;

    step("5. the paper's Table II from its published runs (KITTI 00, monocular, APE after Sim3)");
    let runs = args.shared.join("ssp_paper_runs/00");
    let gt = args.shared.join("kitti/poses/00.txt");
    let times = args.shared.join("kitti/poses/00_times.txt");
    if runs.is_dir() && gt.is_file() && times.is_file() {
        let box_png = args.out.join("table2_kitti00.png");
        let mut c = vec![
            "eval".to_string(),
            "compare".into(),
            "--gt".into(),
            s(&gt),
            "--gt-times".into(),
            s(&times),
        ];
        for g in ["orb", "sp", "ssp"] {
            c.push("--group".into());
            c.push(format!("{g}={}", runs.join(g).join("*.txt").display()));
        }
        c.extend(["--plot".into(), s(&box_png)]);
        let refs: Vec<&str> = c.iter().map(String::as_str).collect();
        dispatch(&cmd(&refs))?;
        say(&format!("box plot written to {}", box_png.display()));
    } else {
        say(&format!(
            "(paper runs not found under {}: skipped)",
            args.shared.display()
        ));
    }

    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(args.out.join("stats.json")).context("reading stats.json")?,
    )?;
    let frames = stats["frames"].as_u64().unwrap_or(0);
    let summary = json!({
        "frames": frames,
        "keyframes": stats["keyframes"],
        "map_points": stats["map_points"],
        "frames_lost": stats["frames_lost"],
        "loops": stats.get("loops").cloned().unwrap_or(serde_json::Value::Null),
        "ate_rmse_m": ate.stats.rmse,
        "ate_percent_of_path": 100.0 * ate.stats.rmse / path_length.max(f64::MIN_POSITIVE),
        "rpe_rmse_m": rpe_t.stats.rmse,
        "fps": stats["fps"],
        "model": stats["model"],
        "recording": rerun_built.then(|| s(&recording)),
        "map": s(&map_file),
        "seconds": {"synth": t_synth, "slam": t_run, "total": started.elapsed().as_secs_f64()},
    });
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    if args.json {
        println!("{summary}");
        return Ok(());
    }
    if quiet {
        return Ok(());
    }
    println!("\n=== summary");
    println!(
        "{frames} frames, {} keyframes, {} map points, {} lost; loops closed: {}",
        stats["keyframes"],
        stats["map_points"],
        stats["frames_lost"],
        stats
            .get("loops")
            .map(|l| l.to_string())
            .unwrap_or_else(|| "not reported by this SLAM build".into())
    );
    println!(
        "ATE (SE3-aligned RMSE) {:.3} m = {:.2} % of the {:.0} m path; RPE {:.3} m/frame; \
         {:.1} frames/s ({model_arch})",
        ate.stats.rmse,
        100.0 * ate.stats.rmse / path_length.max(f64::MIN_POSITIVE),
        path_length,
        rpe_t.stats.rmse,
        stats["fps"].as_f64().unwrap_or(0.0)
    );
    println!(
        "outputs in {} ({:.0} s): trajectory.txt, stats.json, ape_rpe.json, trajectory.png, \
         map.sspmap, summary.json",
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    if rerun_built {
        println!(
            "open the recording: rerun {}   (viewer: pip install rerun-sdk==0.36.3, or bash \
             scripts/setup-rerun.sh)",
            recording.display()
        );
    } else {
        println!(
            "no recording: this ssp was built without the `rerun` feature (scripts/demo.sh \
             builds with it)"
        );
    }
    Ok(())
}
