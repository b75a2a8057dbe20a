//! `ssp demo`: the README's first command, end to end on embedded defaults, as function calls
//! into this crate and the ones below (no command line is rebuilt, no process started):
//!
//! 1. renders a synthetic KITTI-format stereo sequence **with a loop** (the `loop` preset, 300
//!    frames taken every second pose of its 600, at half KITTI resolution 620×188; reused if a
//!    complete one is already there),
//! 2. describes it ([`crate::info::describe`]) and draws ORB and the default model's keypoints
//!    on its first frame,
//! 3. runs stereo SLAM with the project's default model ([`crate::extractor::default_model`])
//!    through [`crate::run::run_sequence`] (threaded, the default), writing the run's outputs,
//!    the saved map `map.sspmap` and, when the caller's observer records one, `run.rrd`,
//! 4. evaluates it against the ground truth: APE and RPE (SE3 alignment; `ape_rpe.json`) and a
//!    PNG of the trajectories (`trajectory.png`),
//! 5. reproduces the Semantic SuperPoint paper's Table II comparison (ORB vs Sp vs SSp, APE after
//!    Sim3 alignment, Kruskal–Wallis p) from its published runs when the shared data has them,
//! 6. writes `summary.json` (frames, keyframes, loops closed, ATE, fps) and returns it.

use std::path::{Path, PathBuf};

use serde_json::json;
use ssp_datasets::kitti::KittiSequence;
use ssp_eval::compare::CompareOptions;
use ssp_eval::input::LoadOptions;
use ssp_eval::AlignmentKind;
use ssp_synth::{self as synth, PathSource, Preset, SynthOptions, TextureSource};

use crate::evaluation::{
    compare_globs, comparison_text, plot_comparison, plot_run_ape, run_errors,
};
use crate::extractor::{
    default_model, draw_keypoints, load_image, ExtractorArch, ExtractorSpec, ModelExtractorSettings,
};
use crate::registry::{data_dir, ModelRegistry, RegistryRequest};
use crate::run::{run_sequence, RunObserver, RunSpec};
use crate::{bail, Context, Result};

/// The demo's settings (`ssp demo`'s options).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSpec {
    /// Output folder.
    pub out: PathBuf,
    /// The shared data folder (photos for the textures, KITTI poses, paper runs, sp-v1).
    pub shared: PathBuf,
    /// Synthetic preset to render (it should contain a loop).
    pub preset: String,
    /// Frames to render.
    pub frames: usize,
    /// Take every S-th pose of the preset's path.
    pub stride: usize,
    /// Image width (intrinsics scale with it).
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Where the models are found.
    pub models: RegistryRequest,
    /// The recording the SLAM run's observer writes, if any.
    pub recording: Option<PathBuf>,
}

impl Default for DemoSpec {
    fn default() -> Self {
        Self {
            out: PathBuf::from("demo-out"),
            shared: data_dir(),
            preset: "loop".into(),
            frames: 300,
            stride: 2,
            width: 620,
            height: 188,
            models: RegistryRequest::Search,
            recording: None,
        }
    }
}

/// The demo's run settings (`demo-out/demo.toml`): `configs/synthetic.toml` as it is. The
/// learned extractors' point-count thresholds scale to their keypoints (about 300 at 620×188,
/// where ORB keeps its 2000), so the demo needs no threshold of its own.
pub const DEMO_CONFIG: &str = "# Written by `ssp demo`: configs/synthetic.toml.
[slam]
fps = 10.0
th_depth = 35.0
min_init_points = 500

[orb]
n_features = 2000
scale_factor = 1.2
n_levels = 8
";

/// How the demo talks to its caller.
pub struct DemoIo<'a> {
    /// A line (or block) of text for the user.
    pub say: &'a mut dyn FnMut(&str),
    /// Rendering progress (frames done, total); returning false stops the rendering.
    pub synth_progress: &'a (dyn Fn(usize, usize) -> bool + Sync),
    /// The SLAM run's observer (progress bar, recording).
    pub observer: &'a mut dyn RunObserver,
}

/// Runs the demo; returns `summary.json`'s content.
pub fn run_demo(spec: &DemoSpec, io: DemoIo<'_>) -> Result<serde_json::Value> {
    let DemoIo {
        say,
        synth_progress,
        observer,
    } = io;
    let started = std::time::Instant::now();
    // Where the models come from, before anything is rendered: a wrong --models fails at once.
    let registry = ModelRegistry::resolve(&spec.models)?;
    let out = &spec.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let synth_root = out.join("synth");
    let seq = synth_root.join("sequences").join("00");

    heading(
        say,
        "1. synthetic stereo sequence with a loop, with ground truth",
    );
    if KittiSequence::open(&seq, None).is_ok() {
        say(&format!(
            "reusing the complete sequence in {}",
            seq.display()
        ));
    } else {
        if synth_root.exists() {
            std::fs::remove_dir_all(&synth_root)
                .with_context(|| format!("cannot clear {}", synth_root.display()))?;
        }
        let preset = Preset::from_name(&spec.preset).with_context(|| {
            format!(
                "unknown preset '{}' (known: {})",
                spec.preset,
                Preset::NAMES.join(", ")
            )
        })?;
        let photos = spec.shared.join("photos");
        if !photos.is_dir() {
            bail!(
                "photo folder {} is missing: the demo textures its world with these photos \
                 (give --shared DIR or set SSP_DATA_DIR)",
                photos.display()
            );
        }
        let mut opt = SynthOptions::new(
            PathSource::Preset(preset),
            synth_root.clone(),
            0,
            TextureSource::Photos(photos),
        );
        opt.use_kitti_poses_in(&spec.shared);
        opt.frames = Some(spec.frames);
        opt.stride = spec.stride;
        opt.width = Some(spec.width);
        opt.height = Some(spec.height);
        let summary = synth::generate(&opt, synth_progress).with_context(|| {
            format!("rendering the demo sequence into {}", synth_root.display())
        })?;
        say(&format!(
            "wrote {} stereo frames {}x{} to {} in {:.2} s",
            summary.frames_written,
            summary.width,
            summary.height,
            summary.sequence_dir.display(),
            summary.seconds
        ));
    }
    let t_synth = started.elapsed().as_secs_f64();

    heading(
        say,
        "2. what the sequence holds, and keypoints on its first left frame",
    );
    let (_, info) = crate::info::describe(&seq, None)?;
    say(info.trim_end());
    let frame = seq.join("image_0").join("000000.png");
    let image = load_image(&frame)?;
    let orb_png = out.join("keypoints_orb.png");
    let orb = ExtractorSpec::new(ExtractorArch::Orb)
        .build()?
        .extract(&image)?;
    draw_keypoints(&frame, &orb, &orb_png)?;
    say(&format!(
        "ORB: {} keypoints, drawn to {}",
        orb.len(),
        orb_png.display()
    ));
    let model = default_model(None, None, &registry)?;
    let model_arch = model.arch.name();
    if let Some(w) = model.weights.as_ref().filter(|w| w.is_file()) {
        let png = out.join(format!("keypoints_{model_arch}.png"));
        // The threshold the SLAM run uses: a trained model's own (its extractor.toml).
        let threshold = ModelExtractorSettings::for_model(&model)?
            .detection_threshold
            .unwrap_or(ssp_features::postprocess::DEFAULT_THRESHOLD);
        let f = ExtractorSpec {
            weights: Some(w.clone()),
            top_k: Some(1000),
            threshold,
            ..ExtractorSpec::new(model.arch)
        }
        .build()?
        .extract(&image)?;
        draw_keypoints(&frame, &f, &png)?;
        say(&format!(
            "{model_arch}: {} keypoints at threshold {threshold}, drawn to {}",
            f.len(),
            png.display()
        ));
    }

    heading(
        say,
        &format!(
            "3. stereo SLAM with the default model ({model_arch}: {})",
            model.source
        ),
    );
    let map_file = out.join("map.sspmap");
    let config = out.join("demo.toml");
    std::fs::write(&config, DEMO_CONFIG)
        .with_context(|| format!("cannot write {}", config.display()))?;
    let mut run = RunSpec::new(&seq, out);
    run.config = Some(config);
    run.save_map = Some(map_file.clone());
    run.models = spec.models.clone();
    run.recording = spec.recording.clone();
    let t_run0 = std::time::Instant::now();
    let outputs = run_sequence(&run, observer)?;
    let t_run = t_run0.elapsed().as_secs_f64();
    let stats = &outputs.stats;
    say(&format!(
        "{} frames in {:.1} s ({:.1} frames/s, {}): {} keyframes, {} map points, {} lost",
        stats.frames,
        stats.wall_s,
        stats.fps,
        stats.precision_reason.as_deref().unwrap_or("no network"),
        stats.keyframes,
        stats.map_points,
        stats.frames_lost
    ));

    heading(
        say,
        "4. APE and RPE against the ground truth (SE3 alignment)",
    );
    let gt_poses = synth_root.join("poses").join("00.txt");
    let traj = out.join("trajectory.txt");
    let plot = out.join("trajectory.png");
    let errors = run_errors(&gt_poses, &traj, AlignmentKind::Se3)?;
    plot_run_ape(&plot, &traj, &errors, AlignmentKind::Se3)?;
    let (ate, rpe_t, path_length) = (&errors.ape, &errors.rpe, errors.path_length_m);
    say(&format!(
        "APE rmse {:.4} m, mean {:.4} m, max {:.4} m over {} poses; RPE rmse {:.4} m; plot {}",
        ate.stats.rmse,
        ate.stats.mean,
        ate.stats.max,
        ate.stats.n,
        rpe_t.stats.rmse,
        plot.display()
    ));
    let ape_rpe = json!({
        "ape": {"rmse": ate.stats.rmse, "mean": ate.stats.mean, "max": ate.stats.max,
                "n": ate.stats.n, "align": "se3"},
        "rpe": {"rmse": rpe_t.stats.rmse, "mean": rpe_t.stats.mean, "n": rpe_t.stats.n,
                "delta_frames": 1, "align": "se3"},
        "path_length_m": path_length,
    });
    std::fs::write(
        out.join("ape_rpe.json"),
        serde_json::to_string_pretty(&ape_rpe)? + "\n",
    )?;

    heading(
        say,
        "5. the paper's Table II from its published runs (KITTI 00, monocular, APE after Sim3)",
    );
    table2(spec, &mut *say)?;

    let ate_percent = 100.0 * ate.stats.rmse / path_length.max(f64::MIN_POSITIVE);
    let summary = json!({
        "frames": stats.frames,
        "keyframes": stats.keyframes,
        "map_points": stats.map_points,
        "frames_lost": stats.frames_lost,
        "loops": stats.loops,
        "ate_rmse_m": ate.stats.rmse,
        "ate_percent_of_path": ate_percent,
        "rpe_rmse_m": rpe_t.stats.rmse,
        "path_length_m": path_length,
        "fps": stats.fps,
        "precision": stats.precision,
        "deterministic": stats.deterministic,
        "model": stats.model,
        "registry": stats.registry,
        "recording": spec.recording.as_ref().map(|r| r.display().to_string()),
        "map": map_file.display().to_string(),
        "seconds": {"synth": t_synth, "slam": t_run, "total": started.elapsed().as_secs_f64()},
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    Ok(summary)
}

/// A step's title line.
fn heading(say: &mut dyn FnMut(&str), title: &str) {
    say(&format!("\n=== {title}"));
}

/// Step 5: the paper's Table II from its published runs in the shared data, if there.
fn table2(spec: &DemoSpec, say: &mut dyn FnMut(&str)) -> Result<()> {
    let runs = spec.shared.join("ssp_paper_runs/00");
    let gt = spec.shared.join("kitti/poses/00.txt");
    let times = spec.shared.join("kitti/poses/00_times.txt");
    if !(runs.is_dir() && gt.is_file() && times.is_file()) {
        say(&format!(
            "(paper runs not found under {}: skipped)",
            spec.shared.display()
        ));
        return Ok(());
    }
    let groups: Vec<(String, String)> = ["orb", "sp", "ssp"]
        .iter()
        .map(|g| {
            (
                g.to_string(),
                runs.join(g).join("*.txt").display().to_string(),
            )
        })
        .collect();
    let load = LoadOptions {
        gt_times: Some(times),
        ..LoadOptions::default()
    };
    let opts = CompareOptions::default();
    let c = compare_globs(&gt, &groups, &load, &opts)?;
    say(comparison_text(&c, &opts).trim_end());
    let box_png = spec.out.join("table2_kitti00.png");
    plot_comparison(&box_png, &c, &opts)?;
    say(&format!("box plot written to {}", box_png.display()));
    Ok(())
}

/// The summary lines `ssp demo` prints from [`run_demo`]'s result.
pub fn summary_text(summary: &serde_json::Value, out: &Path) -> String {
    let f = |k: &str| summary[k].as_f64().unwrap_or(f64::NAN);
    let mut t = format!(
        "{} frames, {} keyframes, {} map points, {} lost; loops closed: {}\n",
        summary["frames"],
        summary["keyframes"],
        summary["map_points"],
        summary["frames_lost"],
        summary["loops"]
    );
    t.push_str(&format!(
        "ATE (SE3-aligned RMSE) {:.3} m = {:.2} % of the {:.0} m path; RPE {:.3} m/frame; \
         {:.1} frames/s ({}, {}, {})\n",
        f("ate_rmse_m"),
        f("ate_percent_of_path"),
        f("path_length_m"),
        f("rpe_rmse_m"),
        f("fps"),
        summary["model"]["arch"].as_str().unwrap_or("?"),
        summary["precision"].as_str().unwrap_or("no network"),
        if summary["deterministic"].as_bool().unwrap_or(false) {
            "deterministic"
        } else {
            "threaded"
        }
    ));
    t.push_str(&format!(
        "outputs in {} ({:.0} s): trajectory.txt, stats.json, ape_rpe.json, trajectory.png, \
         map.sspmap, summary.json",
        out.display(),
        summary["seconds"]["total"].as_f64().unwrap_or(f64::NAN)
    ));
    t
}
