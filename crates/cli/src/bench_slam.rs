//! `ssp bench slam`: the SLAM paths side by side on one rendered KITTI-size sequence.
//!
//! Renders once (`ssp synth --preset kitti00`, 1241x376, `--frames` frames; reused when
//! `OUT/synth` already holds them, or `--sequence DIR` given), then runs each extractor
//! (`--arches`, default `orb,sp-v1,default`: `default` is what `ssp run` uses without
//! `--arch`, the shipped model; `NAME@S`, e.g. `default@0.5`, runs a learned extractor with
//! `--input-scale S`) in each mode (`--modes`, default `threaded,deterministic`) as
//! its own `ssp run` process with its defaults (so its peak memory is its own), one after the
//! other. Per run it reads `stats.json` and computes the ATE (SE3-aligned RMSE of the
//! per-frame trajectory against the ground truth, as `ssp eval ape --align se3`):
//! frames/s over the run's wall clock, median and p95 ms per frame of extraction, stereo
//! matching and tracking, median and p95 ms per keyframe of local mapping and local BA, the
//! total milliseconds of loop closing, keyframes (and per 100 frames), ATE, peak resident
//! memory and how the run ended. It prints a table and writes `OUT/bench_slam.json`.
//!
//! This is a benchmark, not a test: figures depend on the machine and its load (the load
//! average before and after is recorded).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::{json, Value};
use ssp_app::evaluation::run_errors;
use ssp_eval::AlignmentKind;

/// Arguments of `ssp bench slam`.
#[derive(Debug, Args)]
pub struct BenchSlamArgs {
    /// Output folder: the rendered sequence (`synth/`), one folder per run (`runs/`), and
    /// `bench_slam.json`.
    #[arg(long, default_value = "bench-slam")]
    pub out: PathBuf,
    /// Frames to render (kitti00 preset, 1241x376).
    #[arg(long, default_value_t = 500)]
    pub frames: usize,
    /// Seed of the rendered world.
    #[arg(long, default_value_t = 11)]
    pub seed: u64,
    /// Run on this KITTI-format sequence folder (with its ground truth) instead of rendering.
    #[arg(long)]
    pub sequence: Option<PathBuf>,
    /// Ground-truth poses of `--sequence` (default: the layout's `poses/NN.txt`).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Extractors, comma-separated: orb, sp-v1, sp, ssp, default (the shipped model); a
    /// learned one as NAME@S runs with `--input-scale S` (e.g. default@0.5).
    #[arg(long, value_delimiter = ',', default_value = "orb,sp-v1,default")]
    pub arches: Vec<String>,
    /// Modes, comma-separated: threaded (the default of `ssp run`), deterministic, realtime.
    #[arg(long, value_delimiter = ',', default_value = "threaded,deterministic")]
    pub modes: Vec<String>,
    /// Extra arguments for every `ssp run` (e.g. `--run-args=--precision=f32`).
    #[arg(long, value_delimiter = ' ', allow_hyphen_values = true)]
    pub run_args: Vec<String>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// `NAME` or `NAME@S` of `--arches`: the extractor and the input scale, checked.
fn split_arch(x: &str) -> Result<(&str, Option<&str>)> {
    let (name, scale) = match x.split_once('@') {
        Some((n, s)) => (n, Some(s)),
        None => (x, None),
    };
    if !matches!(name, "orb" | "sp-v1" | "sp" | "ssp" | "default") {
        bail!("--arches: unknown extractor {name:?} (orb, sp-v1, sp, ssp, default)");
    }
    if let Some(s) = scale {
        let ok = s
            .parse::<f32>()
            .is_ok_and(|v| v > 0.0 && v <= ssp_features::MAX_INPUT_SCALE);
        if !ok || name == "orb" {
            bail!("--arches: {x:?}: the input scale after @ must be in (0, 4], for a learned extractor");
        }
    }
    Ok((name, scale))
}

/// Runs `ssp bench slam`.
pub fn run(a: BenchSlamArgs) -> Result<()> {
    for m in &a.modes {
        if !matches!(m.as_str(), "threaded" | "deterministic" | "realtime") {
            bail!("--modes: unknown mode {m:?} (threaded, deterministic, realtime)");
        }
    }
    for x in &a.arches {
        split_arch(x)?;
    }
    let exe = std::env::current_exe().context("cannot find the ssp executable")?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let (sequence, gt) = match &a.sequence {
        Some(s) => {
            let gt = match &a.gt {
                Some(g) => g.clone(),
                None => default_gt(s)?,
            };
            (s.clone(), gt)
        }
        None => render(&exe, &a)?,
    };
    let load_before = load_average();
    let mut rows = Vec::new();
    for arch in &a.arches {
        for mode in &a.modes {
            let dir = a.out.join("runs").join(format!("{arch}-{mode}"));
            let mut cmd = Command::new(&exe);
            cmd.args(["-q", "run"])
                .arg(&sequence)
                .arg("--out")
                .arg(&dir);
            let (name, scale) = split_arch(arch)?;
            if name != "default" {
                cmd.args(["--arch", name]);
            }
            if let Some(scale) = scale {
                cmd.args(["--input-scale", scale]);
            }
            match mode.as_str() {
                "deterministic" => {
                    cmd.arg("--deterministic");
                }
                "realtime" => {
                    cmd.arg("--realtime");
                }
                _ => {}
            }
            cmd.args(&a.run_args);
            if !a.json {
                eprintln!("bench slam: {arch} {mode} ...");
            }
            let t = Instant::now();
            let out = cmd.output().context("cannot start ssp run")?;
            let wall = t.elapsed().as_secs_f64();
            if !out.status.success() {
                bail!(
                    "ssp run {arch} {mode} failed: {}",
                    String::from_utf8_lossy(&out.stderr).trim()
                );
            }
            let stats: Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join("stats.json"))
                    .with_context(|| format!("{}: no stats.json", dir.display()))?,
            )
            .with_context(|| format!("{}: bad stats.json", dir.display()))?;
            // A run whose trajectory cannot be aligned (a straight path, nothing tracked) keeps
            // its row, with the reason instead of an ATE.
            let ate = run_errors(&gt, &dir.join("trajectory.txt"), AlignmentKind::Se3)
                .map(|e| e.ape.stats.rmse)
                .map_err(|e| e.to_string());
            rows.push(row(arch, mode, &stats, ate, wall));
        }
    }
    let report = json!({
        "sequence": sequence.display().to_string(),
        "gt": gt.display().to_string(),
        "frames": a.frames,
        "seed": a.seed,
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "runs": rows,
    });
    let path = a.out.join("bench_slam.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", table(&report));
        println!("written to {}", path.display());
    }
    Ok(())
}

/// `poses/NN.txt` two levels above a `sequences/NN` folder.
fn default_gt(seq: &Path) -> Result<PathBuf> {
    let name = seq
        .file_name()
        .context("--sequence has no folder name")?
        .to_string_lossy()
        .into_owned();
    let gt = seq
        .parent()
        .and_then(Path::parent)
        .map(|root| root.join("poses").join(format!("{name}.txt")))
        .context("--sequence: cannot place poses/NN.txt; give --gt")?;
    if !gt.is_file() {
        bail!("{}: no ground truth (give --gt)", gt.display());
    }
    Ok(gt)
}

/// Renders the kitti00 sequence into `OUT/synth` unless it is there already.
fn render(exe: &Path, a: &BenchSlamArgs) -> Result<(PathBuf, PathBuf)> {
    let root = a.out.join("synth");
    let seq = root.join("sequences").join("00");
    let gt = root.join("poses").join("00.txt");
    let times = std::fs::read_to_string(seq.join("times.txt")).unwrap_or_default();
    if times.lines().count() == a.frames && gt.is_file() {
        return Ok((seq, gt));
    }
    if !a.json {
        eprintln!(
            "bench slam: rendering {} frames of kitti00 (seed {}) ...",
            a.frames, a.seed
        );
    }
    let out = Command::new(exe)
        .args(["-q", "synth", "--preset", "kitti00", "--seq", "00"])
        .args([
            "--frames",
            &a.frames.to_string(),
            "--seed",
            &a.seed.to_string(),
        ])
        .arg("--out")
        .arg(&root)
        .output()
        .context("cannot start ssp synth")?;
    if !out.status.success() {
        bail!(
            "ssp synth failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok((seq, gt))
}

/// One run's figures.
fn row(
    arch: &str,
    mode: &str,
    stats: &Value,
    ate: std::result::Result<f64, String>,
    wall_s: f64,
) -> Value {
    let ms = |table: &str, stage: &str| {
        json!({
            "median": stats[table][stage]["median"],
            "p95": stats[table][stage]["p95"],
        })
    };
    let frames = stats["frames"].as_f64().unwrap_or(0.0);
    let keyframes = stats["keyframes"].as_f64().unwrap_or(0.0);
    json!({
        "arch": arch,
        "extractor": stats["arch"],
        "mode": mode,
        "precision": stats["precision"],
        "input_scale": stats["input_scale"],
        "stereo": stats["stereo"],
        "fps": stats["fps"],
        "process_wall_s": wall_s,
        "ms_per_frame": {
            "extraction": ms("ms", "extraction"),
            "stereo": ms("ms", "stereo"),
            "tracking": ms("ms", "tracking"),
        },
        "ms_per_keyframe": {
            "local_map": ms("ms_per_keyframe", "local_map"),
            "local_ba": ms("ms_per_keyframe", "local_ba"),
        },
        "loop_closing_ms": stats["loop_closing_ms"],
        "loops": stats["loops"].as_array().map_or(0, |l| l.len()),
        "keyframes": stats["keyframes"],
        "keyframes_per_100_frames": if frames > 0.0 { 100.0 * keyframes / frames } else { 0.0 },
        "ate_m": ate.as_ref().ok(),
        "ate_error": ate.as_ref().err(),
        "peak_rss_mb": stats["peak_rss_mb"],
        "mapper_waits": stats["mapper_waits"],
        "frames_lost": stats["frames_lost"],
        "frames_not_initialized": stats["frames_not_initialized"],
        "status": stats["status"],
    })
}

/// The report as a Markdown table.
fn table(report: &Value) -> String {
    let mut t = String::from(
        "| extractor | mode | precision, stereo | frames/s | extraction ms (median / p95) | stereo ms | \
         tracking ms | local map ms/KF | local BA ms/KF | loop closing ms | keyframes (/100 \
         frames) | ATE m | peak RSS MB | status |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let mp = |v: &Value| format!("{:.0} / {:.0}", f(&v["median"]), f(&v["p95"]));
    for r in report["runs"].as_array().into_iter().flatten() {
        t.push_str(&format!(
            "| {} | {} | {}, {} | {:.2} | {} | {} | {} | {} | {} | {:.0} | {} ({:.0}) | {:.3} | {:.0} | {}{} |\n",
            match r["input_scale"].as_f64() {
                Some(s) if s != 1.0 => format!("{} @{s}", r["extractor"].as_str().unwrap_or("?")),
                _ => r["extractor"].as_str().unwrap_or("?").to_string(),
            },
            r["mode"].as_str().unwrap_or("?"),
            r["precision"].as_str().unwrap_or("–"),
            r["stereo"].as_str().unwrap_or("?"),
            f(&r["fps"]),
            mp(&r["ms_per_frame"]["extraction"]),
            mp(&r["ms_per_frame"]["stereo"]),
            mp(&r["ms_per_frame"]["tracking"]),
            mp(&r["ms_per_keyframe"]["local_map"]),
            mp(&r["ms_per_keyframe"]["local_ba"]),
            f(&r["loop_closing_ms"]),
            r["keyframes"],
            f(&r["keyframes_per_100_frames"]),
            f(&r["ate_m"]),
            f(&r["peak_rss_mb"]),
            r["status"].as_str().unwrap_or("?"),
            match r["frames_not_initialized"].as_u64() {
                Some(n) if n > 0 => format!(", {n} not initialised"),
                _ => String::new(),
            }
        ));
    }
    t
}

/// The 1, 5 and 15 minute load averages from `/proc/loadavg` (empty if unreadable).
pub(crate) fn load_average() -> Vec<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .filter_map(|v| v.parse().ok())
        .collect()
}
