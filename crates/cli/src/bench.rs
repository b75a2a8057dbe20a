//! `ssp bench extract`: SuperPoint speed at 480x640 and 1241x376, network and post-processing
//! timed separately, for each requested precision; agreement of reduced precision with f32
//! (fraction of keypoints within 1 px, median descriptor cosine); achieved GFLOP/s of the network
//! (FLOPs counted analytically, `2 Cin Cout k^2 Hout Wout` per convolution) against the GFLOP/s of
//! a large matrix multiply on the same threads; and, with `--python`, the same network in
//! PyTorch from `benches/superpoint_torch_bench.py` in the same run.
//!
//! Each requested executor (`--backends`, default the channels-last and the blocked oneDNN
//! executors) is timed; agreement is measured against the f32 run of the same executor. The
//! machine's load average (`/proc/loadavg`) is recorded before and after, since the machine is
//! shared and timings are only meaningful at low load.
//!
//! Figures are medians over `--iters` runs after `--warmup` runs (and the minimum, `min ms`);
//! with `--order interleaved` (the default) the precisions of one executor are interleaved (each
//! iteration runs every precision once, in a rotating order), so that a change of load on the
//! shared machine affects them alike; `--order blocks` times each precision's runs back to back,
//! as the Python script does (its caches and heap then hold one network's activations only).
//!
//! `ssp bench slam` is [`crate::bench_slam`].

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use ssp_features::postprocess::PostConfig;
use ssp_features::superpoint::{Precision, SuperPointExtractor};
use ssp_features::{Arch, Features, GrayImage};

use crate::bench_slam::load_average;
use crate::extract::ExtractorArgs;

/// Keypoint budget of the post-processing timing the issue asks for.
const POST_TOP_K: usize = 1000;
/// Side of the square matrices of the reference matmul.
const MATMUL_N: i64 = 2048;
/// Default test images (project-root relative): a 640x480 photo and a 1241x376 KITTI-size frame.
const DEFAULT_IMAGES: [&str; 2] = [
    "../shared/data/weights/superpoint_v1/dog_color.jpg",
    "../shared/data/stereo/slambook2_kitti_like/left.png",
];
/// Benchmark sizes (width, height).
const SIZES: [(u32, u32); 2] = [(640, 480), (1241, 376)];

/// `ssp bench` subcommands.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Time the SuperPoint extractor.
    Extract(BenchExtractArgs),
    /// The SLAM paths (orb, sp-v1, the default model; threaded and deterministic) side by side
    /// on one rendered KITTI-size sequence: frames/s, ms per stage, keyframes, ATE, memory.
    Slam(crate::bench_slam::BenchSlamArgs),
}

/// Arguments of `ssp bench extract`.
#[derive(Debug, Args)]
pub struct BenchExtractArgs {
    #[command(flatten)]
    pub extractor: ExtractorArgs,
    /// Precisions to time, comma-separated (f32, bf16, f16, int8; int8 with the channels-last
    /// backend only).
    #[arg(long, value_delimiter = ',', default_value = "f32,bf16")]
    pub precisions: Vec<String>,
    /// Executors to time, comma-separated (channels-last, channels-last-unfused, onednn, eager,
    /// auto).
    #[arg(long, value_delimiter = ',', default_value = "channels-last,onednn")]
    pub backends: Vec<String>,
    /// Timed runs per case.
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// Untimed warm-up runs per case.
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// Python interpreter with torch: also run benches/superpoint_torch_bench.py.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// `interleaved`: every iteration runs each precision once (rotating order); `blocks`: the
    /// iterations of one precision back to back (the Python script's order).
    #[arg(long, value_enum, default_value = "interleaved")]
    pub order: BenchOrder,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Runs `ssp bench`.
/// Order of the timed runs of `ssp bench extract`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BenchOrder {
    /// Each iteration runs every precision once, in a rotating order.
    Interleaved,
    /// All iterations of one precision, then the next.
    Blocks,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Extract(a) => extract(a),
        BenchCommand::Slam(a) => crate::bench_slam::run(a),
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// CPU seconds used by this process so far, all threads (user + system, from `/proc/self/stat`,
/// 10 ms ticks; summed over all timed runs before dividing). Less sensitive than wall time to
/// other processes on a shared machine.
fn cpu_seconds() -> f64 {
    /// Clock ticks per second of `/proc/self/stat` (`sysconf(_SC_CLK_TCK)` on Linux x86-64).
    const TICKS_PER_SECOND: f64 = 100.0;
    /// Fields after the command name: `utime` is the 12th, `stime` the 13th (0-based 11, 12).
    const UTIME: usize = 11;
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<f64> = stat
        .rsplit_once(')')
        .map(|(_, rest)| {
            rest.split_whitespace()
                .map(|v| v.parse().unwrap_or(0.0))
                .collect()
        })
        .unwrap_or_default();
    let get = |i: usize| fields.get(i).copied().unwrap_or(0.0);
    (get(UTIME) + get(UTIME + 1)) / TICKS_PER_SECOND
}

fn load_resized(path: &Path, w: u32, h: u32) -> Result<GrayImage> {
    let img = image::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let img = if (img.width(), img.height()) == (w, h) {
        img
    } else {
        img.resize_exact(w, h, image::imageops::FilterType::Triangle)
    };
    let rgb = img.to_rgb8();
    Ok(GrayImage::from_rgb8(w as usize, h as usize, rgb.as_raw())?)
}

/// Network FLOPs (multiply-adds count 2) of `arch` on a padded `w8 x h8` input.
pub fn network_flops(arch: Arch, w8: usize, h8: usize) -> f64 {
    arch.parameters(0)
        .iter()
        .filter(|(n, s)| n.ends_with(".weight") && s.len() == 4)
        .map(|(n, s)| {
            let scale = if n.starts_with("conv1") || n.starts_with("enc1") {
                1
            } else if n.starts_with("conv2") || n.starts_with("enc2") {
                2
            } else if n.starts_with("conv3") || n.starts_with("enc3") {
                4
            } else {
                8
            };
            let pixels = (w8 / scale) * (h8 / scale);
            2.0 * (s[0] * s[1] * s[2] * s[3]) as f64 * pixels as f64
        })
        .sum()
}

fn matmul_gflops(kind: tch::Kind, iters: usize) -> f64 {
    let opts = (kind, tch::Device::Cpu);
    let a = tch::Tensor::randn([MATMUL_N, MATMUL_N], opts);
    let b = tch::Tensor::randn([MATMUL_N, MATMUL_N], opts);
    let _ = a.matmul(&b);
    let mut t = Vec::new();
    for _ in 0..iters.max(3) {
        let t0 = Instant::now();
        let c = a.matmul(&b);
        let _ = c.sum(kind);
        t.push(t0.elapsed().as_secs_f64());
    }
    2.0 * (MATMUL_N as f64).powi(3) / median(&mut t) / 1e9
}

/// Int8 × int8 → int32 matrix multiply (`aten::_int_mm`, oneDNN on the CPU: AMX-INT8 where the
/// CPU has it) of the same size, in GOP/s (2 N³ multiply-adds per product); NaN if this
/// libtorch has no CPU kernel for it.
fn matmul_int8_gops(iters: usize) -> f64 {
    let opts = (tch::Kind::Int8, tch::Device::Cpu);
    let (Ok(a), Ok(b)) = (
        tch::Tensor::f_randint_low(-128, 128, [MATMUL_N, MATMUL_N], opts),
        tch::Tensor::f_randint_low(-128, 128, [MATMUL_N, MATMUL_N], opts),
    ) else {
        return f64::NAN;
    };
    if a.f_internal_int_mm(&b).is_err() {
        return f64::NAN;
    }
    let mut t = Vec::new();
    for _ in 0..iters.max(3) {
        let t0 = Instant::now();
        let Ok(c) = a.f_internal_int_mm(&b) else {
            return f64::NAN;
        };
        let _ = c.sum(tch::Kind::Int64);
        t.push(t0.elapsed().as_secs_f64());
    }
    2.0 * (MATMUL_N as f64).powi(3) / median(&mut t) / 1e9
}

fn extract(a: BenchExtractArgs) -> Result<()> {
    if a.iters == 0 {
        bail!("--iters must be at least 1");
    }
    let Some(arch) = a.extractor.sp_arch() else {
        bail!("ssp bench extract times the SuperPoint networks (sp-v1, sp, ssp)");
    };
    let threads = a
        .extractor
        .threads
        .unwrap_or_else(|| tch::get_num_threads().max(1) as usize);
    tch::set_num_threads(threads as i32);
    let load_before = load_average();
    let mut rows = Vec::new();
    for backend in &a.backends {
        // The precisions of one backend, interleaved: every iteration runs each of them once
        // (in a rotating order), so a change of machine load affects them alike.
        let mut cases = Vec::new();
        for p in &a.precisions {
            let precision = Precision::parse(p)?;
            // The int8 executor has one layout (uint8 channels-last); it is timed with the
            // channels-last backend and agreement is against that backend's f32 run.
            if precision == Precision::Int8
                && !matches!(backend.as_str(), "channels-last" | "cl" | "auto")
            {
                continue;
            }
            let mut args = a.extractor.clone();
            args.precision = p.clone();
            args.threads = Some(threads);
            args.backend = backend.clone();
            let ex: SuperPointExtractor = args.superpoint()?;
            let mut ex_post = args.superpoint()?;
            ex_post.set_post(PostConfig {
                top_k: Some(POST_TOP_K),
                ..args.post()
            })?;
            cases.push((p.clone(), precision, ex, ex_post));
        }
        let reference_index = cases.iter().position(|c| c.1 == Precision::F32);
        for (si, &(w, h)) in SIZES.iter().enumerate() {
            let img = load_resized(Path::new(DEFAULT_IMAGES[si]), w, h)?;
            let n = cases.len();
            // (case, timed) in the order of the runs; warm-up runs are untimed.
            let schedule: Vec<(usize, bool)> = match a.order {
                BenchOrder::Interleaved => (0..n)
                    .flat_map(|c| (0..a.warmup).map(move |_| (c, false)))
                    .chain((0..a.iters).flat_map(|it| (0..n).map(move |k| ((k + it) % n, true))))
                    .collect(),
                BenchOrder::Blocks => (0..n)
                    .flat_map(|c| (0..a.warmup + a.iters).map(move |i| (c, i >= a.warmup)))
                    .collect(),
            };
            let mut net_t = vec![Vec::new(); n];
            let mut post_t = vec![Vec::new(); n];
            let mut post1k_t = vec![Vec::new(); n];
            let mut net_cpu = vec![0.0; n];
            let mut n1k = vec![0; n];
            let mut last: Vec<Option<Features>> = vec![None; n];
            for (c, timed) in schedule {
                let (_, _, ex, ex_post) = &cases[c];
                if !timed {
                    let raw = ex.forward_raw(&img)?;
                    ex.finish(raw, img.width(), img.height())?;
                    continue;
                }
                let c0 = cpu_seconds();
                let raw = ex.forward_raw(&img)?;
                net_cpu[c] += cpu_seconds() - c0;
                net_t[c].push(raw.network_seconds);
                let raw1k = raw.clone();
                let t0 = Instant::now();
                let f = ex.finish(raw, img.width(), img.height())?;
                post_t[c].push(t0.elapsed().as_secs_f64());
                let t1 = Instant::now();
                let f1k = ex_post.finish(raw1k, img.width(), img.height())?;
                post1k_t[c].push(t1.elapsed().as_secs_f64());
                n1k[c] = f1k.len();
                last[c] = Some(f);
            }
            let reference = reference_index.and_then(|r| last[r].clone());
            for (c, (p, precision, _, _)) in cases.iter().enumerate() {
                let Some(f) = &last[c] else { continue };
                let (w8, h8) = ssp_features::postprocess::padded_size(w as usize, h as usize);
                let flops = network_flops(arch, w8, h8);
                let net_ms = 1e3 * median(&mut net_t[c]);
                let (within, cosine) = match (&reference, precision) {
                    (Some(r), p) if *p != Precision::F32 => r.agreement(f).unwrap_or((0.0, 0.0)),
                    _ => (1.0, 1.0),
                };
                rows.push(serde_json::json!({
                    "impl": "rust-tch",
                    "backend": backend,
                    "precision": p,
                    "width": w,
                    "height": h,
                    "threads": threads,
                    "network_ms": net_ms,
                    "network_min_ms": 1e3 * net_t[c].iter().cloned().fold(f64::INFINITY, f64::min),
                    "network_cpu_ms": 1e3 * net_cpu[c] / a.iters as f64,
                    "post_ms": 1e3 * median(&mut post_t[c]),
                    "post_1000_ms": 1e3 * median(&mut post1k_t[c]),
                    "post_1000_max_ms": 1e3 * post1k_t[c].iter().cloned().fold(0.0, f64::max),
                    "post_1000_keypoints": n1k[c],
                    "keypoints": f.len(),
                    "gflop": flops / 1e9,
                    "gflops_per_s": flops / 1e9 / (net_ms / 1e3),
                    "within_1px_of_f32": within,
                    "median_cosine_to_f32": cosine,
                }));
            }
        }
    }
    let mm32 = matmul_gflops(tch::Kind::Float, a.iters);
    let mm16 = matmul_gflops(tch::Kind::BFloat16, a.iters);
    let mm8 = if a.precisions.iter().any(|p| p == "int8") {
        matmul_int8_gops(a.iters)
    } else {
        f64::NAN
    };
    let mut python = match &a.python {
        Some(py) => Some(run_python(py, &a, threads)?),
        None => None,
    };
    let load_after = load_average();
    // int8 against twice the bf16 matmul: an AMX tile multiply does twice as many int8 as bf16
    // multiply-adds per cycle (Intel's AMX documentation: TDPBUSD 1024 vs TDPBF16PS 512 per
    // tile instruction), and libtorch's `_int_mm` (`mm8`, reported beside it) reaches less than
    // the bf16 matmul here, so it is no hardware reference.
    let peak = |p: &str| match p {
        "bf16" => mm16,
        "int8" => 2.0 * mm16,
        _ => mm32,
    };
    let py_rows = python
        .as_mut()
        .and_then(|p| p.get_mut("rows"))
        .and_then(|r| r.as_array_mut());
    for r in rows.iter_mut().chain(py_rows.into_iter().flatten()) {
        let frac = r["gflops_per_s"].as_f64().unwrap_or(0.0)
            / peak(r["precision"].as_str().unwrap_or("f32"));
        r["fraction_of_matmul_peak"] = serde_json::json!(frac);
    }
    let out = serde_json::json!({
        "arch": arch.name(),
        "threads": threads,
        "order": a.order,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "matmul_2048_gflops_f32": mm32,
        "matmul_2048_gflops_bf16": mm16,
        "matmul_2048_gops_int8": mm8,
        "rust": rows,
        "python": python,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} on {threads} threads, {:?} order; matmul {MATMUL_N}^3: {mm32:.1} GFLOP/s f32, {mm16:.1} GFLOP/s bf16, {mm8:.1} GOP/s int8; load average before {load_before:?}, after {load_after:?}",
        arch.name(),
        a.order
    );
    println!(
        "{:<18} {:<5} {:>10} {:>8} {:>8} {:>8} {:>8} {:>9} {:>6} {:>8} {:>6} {:>7} {:>7}",
        "impl",
        "prec",
        "size",
        "net ms",
        "min ms",
        "cpu ms",
        "post ms",
        "post1k ms",
        "kps",
        "GFLOP/s",
        "peak",
        "<=1px",
        "cos"
    );
    let print = |r: &serde_json::Value| {
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        let name = match r["backend"].as_str() {
            Some(b) => format!("rust-{b}"),
            None => r["impl"].as_str().unwrap_or("?").to_string(),
        };
        println!(
            "{:<18} {:<5} {:>10} {:>8.1} {:>8.1} {:>8.0} {:>8.2} {:>9.2} {:>6} {:>8.1} {:>6.2} {:>7.3} {:>7.4}",
            name,
            r["precision"].as_str().unwrap_or("?"),
            format!("{}x{}", r["width"], r["height"]),
            f("network_ms"),
            f("network_min_ms"),
            f("network_cpu_ms"),
            f("post_ms"),
            f("post_1000_ms"),
            r["keypoints"],
            f("gflops_per_s"),
            f("fraction_of_matmul_peak"),
            f("within_1px_of_f32"),
            f("median_cosine_to_f32"),
        );
    };
    rows.iter().for_each(print);
    if let Some(serde_json::Value::Array(py)) = out.get("python").map(|p| &p["rows"]) {
        py.iter().for_each(print);
    }
    Ok(())
}

/// Runs the PyTorch side of the comparison and returns its JSON.
fn run_python(py: &Path, a: &BenchExtractArgs, threads: usize) -> Result<serde_json::Value> {
    let weights = match &a.extractor.weights {
        Some(p) => p.clone(),
        None => ssp_app::extractor::default_sp_v1_weights(),
    };
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../benches/superpoint_torch_bench.py");
    let mut cmd = Command::new(py);
    // The same heap policy on both sides (crate::heap): it changes int8 by ~25 %.
    if crate::heap::applied() {
        cmd.envs(crate::heap::GLIBC_VARS);
    }
    if a.precisions.iter().any(|p| p == "int8") {
        let scales = match a.extractor.int8_scales.clone() {
            Some(s) => s,
            None => ssp_app::extractor::default_sp_v1_int8_scales()?,
        };
        cmd.arg(&script).arg("--int8-scales").arg(scales);
    } else {
        cmd.arg(&script);
    }
    let out = cmd
        .arg("--weights")
        .arg(&weights)
        .arg("--threads")
        .arg(threads.to_string())
        .arg("--iters")
        .arg(a.iters.to_string())
        .arg("--warmup")
        .arg(a.warmup.to_string())
        .arg("--precisions")
        .arg(a.precisions.join(","))
        .arg("--images")
        .arg(DEFAULT_IMAGES.join(","))
        .output()
        .with_context(|| format!("cannot run {} {}", py.display(), script.display()))?;
    if !out.status.success() {
        bail!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    serde_json::from_slice(&out.stdout).context("the Python benchmark printed no JSON")
}
